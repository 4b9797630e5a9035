#!/usr/bin/env bash
# The long SITL flights left out of the default suite (pytest -m long), e.g. the link-trust
# checks under 2 m GNSS noise, 1 s latency, 800 ms jitter and 50 % loss. About 1 minute.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/pytest -p no:cacheprovider -m long "$@"
