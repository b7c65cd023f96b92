#!/usr/bin/env bash
# The README's main job: installs what it needs, then runs it. Extra arguments go to the program.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
exec .venv/bin/python -m eval.demo "$@"
