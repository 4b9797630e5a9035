"""Coverage-guided fuzzing (atheris, libFuzzer) of the controller's MAVLink receive path.

Not a test (CI runs the hypothesis fuzz tests, tests/fuzz/); ``bench/fuzz.py --atheris S``
runs this for S seconds in a child process. Each input is cut into datagrams (a length
byte, then that many bytes) sent alternately from the vehicle's own address and a
stranger's to a network that has heard vehicle 3 in flight (tests/fuzz/test_link_fuzz.py
``flying_network``), then checks what the hypothesis tests check: nothing escapes, no
vehicle holds a value the controller cannot use, and input with no valid frame in it
changes nothing. swarmctl.link and pymavlink are instrumented, so libFuzzer is led by
their coverage.

    .venv/bin/python -m bench.fuzz_atheris -max_total_time=60 -artifact_prefix=/tmp/atheris-
    .venv/bin/python -m bench.fuzz_atheris CRASH_FILE        # replay one input

Needs ``pip install '.[fuzz]'`` (atheris: a wheel for CPython 3.11 on x86-64 Linux;
elsewhere it builds from source with clang and libFuzzer, or not at all).
"""

from __future__ import annotations

import sys

import atheris

with atheris.instrument_imports(include=["swarmctl.link", "pymavlink.dialects.v20.common"]):
    from swarmctl.link.network import Network  # noqa: F401  (instrumented before the tests import it)

from tests.fuzz.support import no_errors_logged, oracle
from tests.fuzz.test_link_fuzz import STRANGER, VEHICLE, assert_sane, flying_network, network_state

_KEYS = (None, bytes(range(32)))


def one_input(data: bytes) -> None:
    """One libFuzzer input: a signing choice, then datagrams (length byte + bytes)."""
    if not data:
        return
    signing_key = _KEYS[data[0] & 1]
    datagrams: list[bytes] = []
    i = 1
    while i < len(data):
        n = data[i]
        datagrams.append(data[i + 1 : i + 1 + n])
        i += 1 + n
    net, t = flying_network(signing_key)
    for k, datagram in enumerate(datagrams):
        before = network_state(net, t)
        with no_errors_logged():
            net._on_bytes(datagram, VEHICLE if k % 2 == 0 else STRANGER, t)
        if not oracle(datagram, signing_key):
            assert network_state(net, t) == before, datagram.hex()
    assert_sane(net)


def main() -> None:
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
