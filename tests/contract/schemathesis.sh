#!/usr/bin/env bash
# Property-based contract test of the HTTP API: schemathesis reads /openapi.json (whose
# request bodies are typed by the spec schemas), generates requests, and checks that no
# answer is a server error and that every status, media type and body is the documented one.
# Usage: tests/contract/schemathesis.sh target/release/capsubot-server
# The seed is fixed so that a run is reproducible (a failure prints `st replay` steps).
set -euo pipefail
server_bin=$1
work=$(mktemp -d)
trap 'kill "$pid" 2>/dev/null || true; rm -rf "$work"' EXIT
"$server_bin" --listen 127.0.0.1:0 --database "sqlite://$work/contract.db" --workers 2 \
  --addr-file "$work/addr" >"$work/server.log" 2>&1 &
pid=$!
for _ in $(seq 100); do [ -s "$work/addr" ] && break; sleep 0.1; done
base="http://$(cat "$work/addr")"
python3 -m schemathesis.cli run "$base/openapi.json" --max-examples 20 --seed 1 \
  --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance
