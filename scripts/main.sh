#!/usr/bin/env bash
# The main job: every study at a quick scale (or the paper's with --full),
# into a report at out/report.html. Installs what it needs first.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/scripts/setup.sh"
cd "$root"
exec python -m experiments.run_all "$@"
