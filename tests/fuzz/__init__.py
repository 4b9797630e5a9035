"""Fuzz tests (issue 11 item 5): hostile bytes and documents at every input of the system.

Bounded for CI (a few hundred examples per test, ``deadline=None``); ``bench/fuzz.py``
runs the same tests with many more examples (``FUZZ_EXAMPLES`` / ``FUZZ_SCALE``, see
:mod:`tests.fuzz.support`) and prints, per target, the examples tried and the failures.
"""
