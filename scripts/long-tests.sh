#!/usr/bin/env bash
# The long tests left out of the default suite (pytest -m long): SITL flights, e.g. the link-trust
# checks under 2 m GNSS noise, 1 s latency, 800 ms jitter and 50 % loss, the guard under 500 ms latency and 1.5 m GNSS noise, and a guarded Dask run. About 5 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/pytest -p no:cacheprovider -m long "$@"
