"""The ``mqtt`` section: broker, TLS, login, operator-command authorisation, payload bounds.

Secrets never sit in the mission: the password comes from ``password_file`` (read
bounded, 1 KiB) or ``password_env``; an inline ``password`` is refused. TLS files are
checked here (regular files, PEM that loads, an unencrypted key matching its
certificate), so ``swarmctl check`` reports a bad certificate before any flight.
:func:`mqtt_warnings` lists what is valid but unsafe (a password file others can read,
commands or a password in clear text over the network), for ``swarmctl check`` and the
bridge's log. The design and the broker configuration it needs: docs/telemetry.md.
"""

from __future__ import annotations

import os
import re
import ssl
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from swarmctl.errors import FileError
from swarmctl.files import KEY_LIMIT, check_regular_file, read_text_bounded
from swarmctl.mission.schema import COMMAND_ACTIONS, MqttSpec, MqttTlsSpec
from swarmctl.schema import Section, describe, show
from swarmctl.urls import is_loopback_host

__all__ = ["mqtt_warnings", "parse_mqtt"]

TLS_FILE_LIMIT = 1 << 20          # a CA bundle, a certificate or a key: the system bundle is ~200 kB
MAX_SENDER_CHARS = 256
MQTT_KEYS = (
    "host", "port", "topic_prefix", "client_id", "rate_hz", "commands", "qos",
    "vehicle_topics", "username", "password", "password_file", "password_env", "tls",
    "max_payload_bytes", "max_json_depth",
)


def parse_mqtt(sec: Section | None, mission_name: str, control_rate_hz: float,
               base_dir: Path) -> MqttSpec | None:
    if sec is None:
        return None
    sec.only(MQTT_KEYS)
    d = MqttSpec()
    prefix = sec.string("topic_prefix", f"swarmctl/{topic_safe(mission_name)}")
    if any(c in prefix for c in "+#\0") or prefix.startswith("/") or prefix.endswith("/"):
        sec.fail("topic_prefix", f"must not contain '+', '#' or start/end with '/', got {show(prefix)}")
    rate = sec.number("rate_hz", d.rate_hz, minimum=0.0, exclusive_minimum=True)
    if rate > control_rate_hz:
        sec.fail("rate_hz", f"must not exceed control_rate_hz ({control_rate_hz:g}), got {rate:g}")
    if sec.has("password"):
        sec.fail("password", "inline passwords are not allowed; use password_file or password_env")
    username = sec.string("username", "", non_empty=False)
    password, source, password_file = _password(sec, base_dir)
    if password is not None and not username:
        sec.fail("username", "required with a password")
    tls = _tls(sec, base_dir)
    commands, allow = _commands(sec)
    spec = MqttSpec(
        host=sec.string("host", d.host),
        port=sec.integer("port", 8883 if tls is not None else d.port, minimum=1, maximum=65535),
        topic_prefix=prefix,
        client_id=sec.string("client_id", "", non_empty=False),
        rate_hz=rate,
        commands=commands,
        allow=allow,
        max_payload_bytes=sec.integer("max_payload_bytes", d.max_payload_bytes, minimum=64,
                                      maximum=65536),
        max_json_depth=sec.integer("max_json_depth", d.max_json_depth, minimum=1, maximum=64),
        qos=sec.integer("qos", d.qos, minimum=0, maximum=2),
        vehicle_topics=sec.boolean("vehicle_topics", d.vehicle_topics),
        username=username,
        password=password,
        password_source=source,
        password_file=password_file,
        tls=tls,
    )
    sec.finish()
    return spec


def topic_safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-") or "mission"


# --- the password ------------------------------------------------------------------------


def _password(sec: Section, base_dir: Path) -> tuple[str | None, str | None, Path | None]:
    has_file, has_env = sec.has("password_file"), sec.has("password_env")
    if has_file and has_env:
        sec.fail("password_env", "give password_file or password_env, not both")
    if has_file:
        path = _path(sec, "password_file", base_dir)
        try:
            text = read_text_bounded(path, limit_bytes=KEY_LIMIT, what="password file")
        except FileError as err:
            sec.fail("password_file", f"cannot read {err}")
        password = text.strip()
        if not password:
            sec.fail("password_file", f"{path} is empty")
        if "\n" in password or "\r" in password:
            sec.fail("password_file", f"{path} has more than one line; it must hold the password alone")
        return password, f"file:{path}", path
    if has_env:
        name = sec.string("password_env")
        value = os.environ.get(name)
        if value is None:
            sec.fail("password_env", f"environment variable {name} is not set")
        if not value.strip():
            sec.fail("password_env", f"environment variable {name} is empty")
        return value.strip(), f"env:{name}", None
    return None, None, None


def _path(sec: Section, key: str, base_dir: Path) -> Path:
    path = Path(os.path.expanduser(sec.string(key)))
    return path if path.is_absolute() else base_dir / path


# --- TLS ---------------------------------------------------------------------------------------


class _EncryptedKeyError(Exception):
    """The key file asked for a passphrase (raised from ssl's password callback)."""


def _no_passphrase() -> str:
    raise _EncryptedKeyError


def _tls(parent: Section, base_dir: Path) -> MqttTlsSpec | None:
    raw = parent.raw("tls", None)
    if raw is None or raw is False:
        return None
    if raw is True:
        return MqttTlsSpec()
    if not isinstance(raw, Mapping):
        parent.fail("tls", f"expected true, false or a mapping, got {describe(raw)}")
    sec = Section(raw, parent.field("tls"), parent.source)
    sec.only(("enabled", "ca_file", "cert_file", "key_file", "check_hostname"))
    enabled = sec.boolean("enabled", True)
    files: dict[str, Path | None] = {}
    for name in ("ca_file", "cert_file", "key_file"):
        files[name] = _path(sec, name, base_dir) if sec.has(name) else None
    check_hostname = sec.boolean("check_hostname", True)
    sec.finish()
    if not enabled:
        return None
    ca, cert, key = files["ca_file"], files["cert_file"], files["key_file"]
    if key is not None and cert is None:
        sec.fail("key_file", "needs cert_file (the client certificate it belongs to)")
    for name, path, what in (("ca_file", ca, "CA file"), ("cert_file", cert, "certificate file"),
                             ("key_file", key, "key file")):
        if path is not None:
            try:
                check_regular_file(path, limit_bytes=TLS_FILE_LIMIT, what=what)
            except FileError as err:
                sec.fail(name, f"cannot read {err}")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    if ca is not None:
        try:
            context.load_verify_locations(cafile=str(ca))
        except (ssl.SSLError, OSError) as err:
            sec.fail("ca_file", f"{ca}: no PEM certificate could be loaded ({_ssl_reason(err)})")
    if cert is not None:
        try:
            context.load_cert_chain(str(cert), None if key is None else str(key), _no_passphrase)
        except _EncryptedKeyError:
            sec.fail("key_file" if key is not None else "cert_file",
                     f"{key or cert}: the private key is encrypted; swarmctl needs it unencrypted "
                     "(protect it with its file mode, chmod 600)")
        except (ssl.SSLError, OSError) as err:
            sec.fail(*_cert_chain_problem(cert, key, err))
    return MqttTlsSpec(ca_file=ca, cert_file=cert, key_file=key, check_hostname=check_hostname)


def _cert_chain_problem(cert: Path, key: Path | None, err: Exception) -> tuple[str, str]:
    reason = _ssl_reason(err)
    if "KEY_VALUES_MISMATCH" in str(err):
        return "key_file", f"{key}: this key does not belong to the certificate in {cert}"
    probe = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        probe.load_verify_locations(cafile=str(cert))
    except (ssl.SSLError, OSError):
        return "cert_file", f"{cert}: no PEM certificate could be loaded ({reason})"
    if key is None:
        return "cert_file", (f"{cert}: no private key in it ({reason}); give key_file")
    return "key_file", f"{key}: no PEM private key could be loaded ({reason})"


def _ssl_reason(err: Exception) -> str:
    text = str(err)
    return re.sub(r"\s*\(_ssl\.c:\d+\)", "", text).strip() or type(err).__name__


# --- operator commands -------------------------------------------------------------------------


def _commands(parent: Section) -> tuple[bool, tuple[tuple[str, tuple[str, ...]], ...]]:
    raw = parent.raw("commands", None)
    if raw is None or raw is False:
        return False, ()
    if raw is True:
        parent.fail("commands", "true alone would obey anyone; give the senders allowed per action: "
                    "commands: {allow: {land: [alice], hold: [alice, bob]}} (docs/telemetry.md)")
    if not isinstance(raw, Mapping):
        parent.fail("commands", f"expected false or a mapping with allow, got {describe(raw)}")
    sec = Section(raw, parent.field("commands"), parent.source)
    sec.only(("enabled", "allow"))
    enabled = sec.boolean("enabled", True)
    allow_sec = sec.section("allow", required=enabled)
    allow: list[tuple[str, tuple[str, ...]]] = []
    if allow_sec is not None:
        allow_sec.only(COMMAND_ACTIONS)
        for action in COMMAND_ACTIONS:
            if not allow_sec.has(action):
                continue
            senders = _senders(allow_sec.sequence(action), action, allow_sec)
            allow.append((action, senders))
        allow_sec.finish()
        if not allow:
            sec.fail("allow", f"name at least one action ({', '.join(COMMAND_ACTIONS)}) and its senders")
    sec.finish()
    return enabled, tuple(allow)


def _senders(values: Sequence[Any], action: str, sec: Section) -> tuple[str, ...]:
    if not values:
        sec.fail(action, "an empty list; leave the action out to refuse it to everyone")
    out: list[str] = []
    for i, value in enumerate(values):
        where = f"{action}[{i}]"
        if not isinstance(value, str) or not value:
            sec.fail(where, f"expected a sender (an MQTT username or client id), got {describe(value)}")
        if len(value) > MAX_SENDER_CHARS:
            sec.fail(where, f"longer than {MAX_SENDER_CHARS} characters")
        bad = next((c for c in value if c in "/+#" or ord(c) < 0x20 or ord(c) == 0x7F), None)
        if bad is not None:
            sec.fail(where, f"{show(value)} contains {bad!r}; a sender is one MQTT topic level "
                     "(no '/', '+', '#' or control characters)")
        if value not in out:
            out.append(value)
    return tuple(out)


# --- warnings ----------------------------------------------------------------------------------


def mqtt_warnings(spec: MqttSpec) -> list[str]:
    """What is valid but unsafe, one line each, starting with the field it concerns."""
    out: list[str] = []
    if spec.password_file is not None:
        loose = _readable_by_others(spec.password_file)
        if loose:
            out.append(f"mqtt.password_file: {spec.password_file} is readable by {loose}; "
                       f"chmod 600 {spec.password_file}")
    if spec.tls is not None and spec.tls.cert_file is not None:
        key = spec.tls.key_file or spec.tls.cert_file
        loose = _readable_by_others(key)
        if loose:
            field = "key_file" if spec.tls.key_file is not None else "cert_file"
            out.append(f"mqtt.tls.{field}: {key} (a private key) is readable by {loose}; chmod 600 {key}")
    if spec.tls is not None and not spec.tls.check_hostname:
        out.append("mqtt.tls.check_hostname: false: any server with a certificate from the CA can "
                   "pose as the broker")
    if spec.tls is None and not is_loopback_host(spec.host):
        if spec.password is not None:
            out.append(f"mqtt.tls: the broker password crosses the network to {spec.host} in clear "
                       "text; enable tls")
        if spec.commands:
            out.append(f"mqtt.tls: operator commands from {spec.host} arrive without TLS; anyone on "
                       "the path can forge or change them; enable tls")
    if spec.commands and not spec.username:
        out.append("mqtt.commands: the controller logs in anonymously; a broker that lets it in lets "
                   "anyone in, and only the broker's ACL (docs/telemetry.md) vouches for a sender")
    return out


def _readable_by_others(path: Path) -> str:
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return ""
    who = [name for bit, name in ((stat.S_IRGRP, "its group"), (stat.S_IROTH, "others")) if mode & bit]
    if not who:
        return ""
    return f"{' and '.join(who)} (mode {stat.S_IMODE(mode):04o})"

