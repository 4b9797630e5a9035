"""The long fuzz run (issue 11 item 5): every fuzz test with many more examples, per target.

Runs the hypothesis fuzz tests of ``tests/fuzz/`` in a child pytest with each test's CI
example count multiplied by ``--scale`` (``FUZZ_SCALE``; or ``--examples N`` for N each,
``FUZZ_EXAMPLES``), fresh random examples (the ``dev`` hypothesis profile, no example
database, ``--seed`` to repeat a run), and prints per target (the controller's MAVLink
input, the SITL's, the MQTT command parser, the YAML readers) and per test the
examples tried (hypothesis's own count, passing + failing) and the failures; exit status
1 if any test failed. A failing example is printed by pytest with its
``@reproduce_failure`` blob.

    .venv/bin/python -m bench.fuzz                       # x40: about 230 000 examples, ~30 min
    .venv/bin/python -m bench.fuzz --scale 6 --tests     # about 34 000 examples, ~4 min, per-test rows
    .venv/bin/python -m bench.fuzz --scale 1 --profile ci    # exactly the CI run, counted
    .venv/bin/python -m bench.fuzz --examples 20000 -k link
    .venv/bin/python -m bench.fuzz --scale 0 --atheris 300   # only atheris, for 300 s

``--atheris S`` also runs the coverage-guided harness ``bench/fuzz_atheris.py`` (the
controller's receive path) for S seconds and reports its executions. atheris 3.0.0
installs from its wheel for CPython 3.11 on x86-64 Linux (``pip install '.[fuzz]'``);
where it does not install, that row says so and the rest runs.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGETS = {
    "test_link_fuzz": "controller MAVLink input (swarmctl.link)",
    "test_sitl_fuzz": "SITL MAVLink input (sitl_sim)",
    "test_mqtt_commands_fuzz": "MQTT command payloads (telemetry.commands)",
    "test_yaml_fuzz": "YAML readers (mission, experiment, SITL config)",
}
_TEST_HEADER = re.compile(r"^(tests/fuzz/\S+\.py::\S+?):?\s*$")
# "- 50 passing, 0 failing, and 1 invalid test cases" (older hypothesis: "... passing examples, ...")
_COUNTS = re.compile(r"- (\d+) passing[^,]*, (\d+) failing[^,]*, (?:and )?(\d+) invalid")


@dataclass
class TestRun:
    name: str
    examples: int = 0
    failing_examples: int = 0
    invalid: int = 0
    outcome: str = "?"
    seconds: float = 0.0


@dataclass
class Target:
    label: str
    tests: list[TestRun] = field(default_factory=list)

    @property
    def examples(self) -> int:
        return sum(t.examples for t in self.tests)

    @property
    def failures(self) -> int:
        return sum(t.outcome in ("failed", "error") for t in self.tests)


def parse_statistics(text: str) -> dict[str, TestRun]:
    """Per test, hypothesis's example counts from ``--hypothesis-show-statistics`` output."""
    runs: dict[str, TestRun] = {}
    current: TestRun | None = None
    for line in text.splitlines():
        header = _TEST_HEADER.match(line.strip())
        if header:
            name = header.group(1)
            current = runs.setdefault(name, TestRun(name))
            continue
        counts = _COUNTS.search(line)
        if counts and current is not None:
            passing, failing, invalid = (int(x) for x in counts.groups())
            current.examples += passing + failing
            current.failing_examples += failing
            current.invalid += invalid
    return runs


def parse_junit(path: Path, runs: dict[str, TestRun]) -> None:
    """Outcome and duration of each test from pytest's JUnit XML."""
    for case in ET.parse(path).getroot().iter("testcase"):
        module = case.get("classname", "").split(".")[-1]
        name = f"tests/fuzz/{module}.py::{case.get('name')}"
        run = runs.setdefault(name, TestRun(name))
        run.seconds = float(case.get("time") or 0.0)
        kinds = {child.tag for child in case}
        if "failure" in kinds:
            run.outcome = "failed"
        elif "error" in kinds:
            run.outcome = "error"
        elif "skipped" in kinds:
            run.outcome = "skipped"  # (an xfail is reported as skipped)
        else:
            run.outcome = "passed"


def run_pytest(args: argparse.Namespace) -> tuple[dict[str, TestRun], int, str]:
    env = dict(os.environ)
    env.pop("CI", None)  # the ci profile derandomizes: a long run wants fresh examples
    env["HYPOTHESIS_PROFILE"] = args.profile
    env["FUZZ_LONG"] = "1"  # tests.fuzz.support: no example database
    if args.examples:
        env["FUZZ_EXAMPLES"] = str(args.examples)
    else:
        env["FUZZ_SCALE"] = str(args.scale)
    with tempfile.TemporaryDirectory(prefix="fuzz-") as tmp:
        junit = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "tests/fuzz", "-q", "--no-header",
               "--hypothesis-show-statistics", f"--junitxml={junit}", "-o", "timeout=0"]
        if args.seed is not None:
            cmd.append(f"--hypothesis-seed={args.seed}")
        if args.k:
            cmd += ["-k", args.k]
        knob = f"FUZZ_EXAMPLES={args.examples}" if args.examples else f"FUZZ_SCALE={args.scale:g}"
        print("$", knob, " ".join(cmd[1:]), flush=True)
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False)
        runs = parse_statistics(proc.stdout)
        if junit.exists():
            parse_junit(junit, runs)
    return runs, proc.returncode, proc.stdout + proc.stderr


@dataclass
class AtherisRun:
    available: bool
    executions: int = 0
    crashed: bool = False
    seconds: float = 0.0
    note: str = ""


def run_atheris(seconds: int) -> AtherisRun:
    try:
        import atheris  # noqa: F401
    except ImportError:
        return AtherisRun(False, note="atheris is not installed (pip install '.[fuzz]')")
    with tempfile.TemporaryDirectory(prefix="atheris-") as tmp:
        cmd = [sys.executable, "-m", "bench.fuzz_atheris", f"-max_total_time={seconds}",
               f"-artifact_prefix={tmp}/", "-print_final_stats=1"]
        print("$", " ".join(cmd[1:]), flush=True)
        start = time.monotonic()
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False,
                              timeout=seconds + 120)
        elapsed = time.monotonic() - start
        out = proc.stdout + proc.stderr
        done = re.findall(r"stat::number_of_executed_units:\s*(\d+)", out)
        done = done or re.findall(r"#(\d+)\s+DONE", out)
        crashes = sorted(p.name for p in Path(tmp).iterdir())
        run = AtherisRun(True, int(done[-1]) if done else 0, proc.returncode != 0, elapsed)
        if run.crashed:
            tail = "\n".join(out.splitlines()[-40:])
            run.note = f"exit {proc.returncode}; artifacts {crashes}\n{tail}"
    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=40.0,
                    help="multiply each test's CI example count (default 40)")
    ap.add_argument("--examples", type=int, default=0, help="run each test with this many examples instead")
    ap.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: random)")
    ap.add_argument("--profile", default="dev",
                    help="hypothesis profile (default dev: fresh random examples)")
    ap.add_argument("-k", default="", help="pytest -k expression: a subset of the tests")
    ap.add_argument("--tests", action="store_true", help="print a row per test too")
    ap.add_argument("--atheris", type=int, default=0, metavar="S",
                    help="also run the atheris harness for S seconds")
    ap.add_argument("--log", type=Path, default=None, help="write pytest's whole output here")
    args = ap.parse_args(argv)

    status = 0
    if args.scale > 0 or args.examples > 0:
        start = time.monotonic()
        runs, code, output = run_pytest(args)
        elapsed = time.monotonic() - start
        if args.log is not None:
            args.log.write_text(output)
        targets = {key: Target(label) for key, label in TARGETS.items()}
        for run in runs.values():
            module = run.name.split("::")[0].rsplit("/", 1)[-1].removesuffix(".py")
            targets.setdefault(module, Target(module)).tests.append(run)
        print(f"\n{'target':<50} {'tests':>5} {'examples':>9} {'failures':>8}")
        for target in targets.values():
            if target.tests:
                print(f"{target.label:<50} {len(target.tests):>5} {target.examples:>9} {target.failures:>8}")
                if args.tests:
                    for t in sorted(target.tests, key=lambda t: t.name):
                        test = t.name.split("::")[1]
                        print(f"    {test:<72} {t.examples:>7} {t.outcome:>7} {t.seconds:7.1f} s")
        total = sum(t.examples for t in runs.values())
        failed = [t.name for t in runs.values() if t.outcome in ("failed", "error")]
        print(f"{'all':<50} {len(runs):>5} {total:>9} {len(failed):>8}   ({elapsed:.0f} s)")
        if code != 0:
            status = 1
            print("\nFAILED:", *failed, sep="\n  ")
            print("\n".join(output.splitlines()[-60:]))
    if args.atheris > 0:
        harness = run_atheris(args.atheris)
        if not harness.available:
            print(f"\natheris: {harness.note}")
        else:
            verdict = "CRASH" if harness.crashed else "no crash"
            print(f"\natheris (controller MAVLink input): {harness.executions} executions in "
                  f"{harness.seconds:.0f} s, {verdict}")
            if harness.crashed:
                status = 1
                print(harness.note)
    return status


if __name__ == "__main__":
    sys.exit(main())
