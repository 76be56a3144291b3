#!/usr/bin/env bash
# Installs the package into a fresh venv (with pandas and pytest) and runs its tests against
# a real capsubot-server: clients/python/test.sh target/release/capsubot-server
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
server=$(cd "$(dirname "$1")" && pwd)/$(basename "$1")
venv=$(mktemp -d "${TMPDIR:-/tmp}/capsubot-py-XXXXXX")/venv
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check "$here[test]"
cd "$here/tests"
CAPSUBOT_SERVER_BIN=$server CAPSUBOT_ROOT=$here/../.. "$venv/bin/python" -m pytest -q -p no:cacheprovider .
