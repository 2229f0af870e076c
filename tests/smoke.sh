#!/usr/bin/env bash
# Smoke test of a built server: runs the curl examples of proto/README.md against it.
#   tests/smoke.sh path/to/surgscene path/to/weights-dir
# Starts `surgscene serve` on a free loopback port, checks every route and one bad request,
# then sends SIGTERM and expects a clean exit. Needs curl. Frames stay in a temp dir.
set -euo pipefail

BIN=${1:?usage: tests/smoke.sh BIN WEIGHTS_DIR}
WEIGHTS=${2:?usage: tests/smoke.sh BIN WEIGHTS_DIR}
# Absolute paths: the script works in a temporary folder.
BIN=$(cd "$(dirname "$BIN")" && pwd)/$(basename "$BIN")
WEIGHTS=$(cd "$WEIGHTS" && pwd)
WORK=$(mktemp -d)
trap 'kill "$PID" 2>/dev/null || true; rm -rf "$WORK"' EXIT

# A 64x48 gradient PNG and its boxes (tissue first).
echo 'iVBORw0KGgoAAAANSUhEUgAAAEAAAAAwCAIAAAAuKetIAAAGkElEQVRoBQ3BkXMQABjA0ffd/SbJJJlMJkkySZLJJEmSSZIkSTLp7rskmUySySRJkiRJkiSZJEmS9E/Ue7P+i4iIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiGj2ABERERERERERERERERERERERERERERERERERERERERHN3kNEREREREREREREREREREREREREREREREREREREREREs4eIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIaPY+IiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIpo9QkRERERERERERERERERERERERERERERERERERERERESzx4iIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIho9gQRERERERERERERERERERERERERERERERERERERERERzT5ARERERERERERERERERERERERERERERERERERERERERLMPEREREREREREREREREREREREREREREREREREREREREdHsKSIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiKafYSIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIZh8jIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiotkzRERERERERERERERERERERERERERERERERERERERERDR7joiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIhmnyAiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiKi2aeIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIaPYZIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIpq9QERERERERERERERERERERERERERERERERERERERERESzzxERERERERERERERERERERERERERERERERERERERERHR7AtERERERERERERERERERERERERERERERERERERERERENPsSEREREREREREREREREREREREREREREREREREREREREc2+QkRERERERERERERERERERERERERERERERERERERERESzrxERERERERERERERERERERERERERERERERERERERERHR7CUiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIimn2DiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiGbfIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIqLZd4iIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIho9goRERERERERERERERERERERERERERERERERERERERERzV4jIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiotn3iIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiGj2BhERERERERERERERERERERERERERERERERERERERERHN3iIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiKi2Q+IiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIaPYjIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIpr9hIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIhmPyMiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiKi2S+IiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIaPYrIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIpr9hoiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIhmvyMiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiKi2R+IiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIiIaPYOEREREREREREREREREREREREREREREREREREREREREc3+RERERERERERERERERERERERERERERERERERERERERESzvxARERERERERERERERERERERERERERERERERERERERHR7G9ERERERERERERERERERERERERERERERERERERERERENPsHEREREREREREREREREREREREREREREREREREREREREc3+RURERERERERERERERERERERERERERERERERERERERET/AMCMXXmylCf/AAAAAElFTkSuQmCC' | base64 -d > "$WORK/frame.png"
cat > "$WORK/boxes.json" <<'JSON'
[{"label": "kidney", "box": [0, 0, 63, 47]},
 {"label": "bipolar_forceps", "box": [5, 5, 30, 40]}]
JSON

"$BIN" serve --weights "$WEIGHTS" --addr 127.0.0.1:0 --data-dir "$WORK/data" > "$WORK/out.log" 2> "$WORK/err.log" &
PID=$!
for _ in $(seq 1 600); do
    grep -q 'serving on' "$WORK/out.log" 2>/dev/null && break
    kill -0 "$PID" 2>/dev/null || { echo "server exited:"; cat "$WORK/err.log"; exit 1; }
    sleep 0.1
done
URL=$(sed -n 's/.*serving on \(http:[^ ]*\).*/\1/p' "$WORK/out.log")
[ -n "$URL" ] || { echo "server did not start"; cat "$WORK/err.log"; exit 1; }
echo "server at $URL"

fail() { echo "FAIL: $*"; exit 1; }
# GET a route into a file (not a pipe: `grep -q` would close it early and fail curl).
get_has() { curl -fsS "$URL$1" -o got.txt && grep -q "$2" got.txt || fail "GET $1 lacks $2"; }
cd "$WORK"

get_has /healthz '"ok"'
get_has /readyz '"ready"'
get_has /v1/model '"node_classes"'
get_has /v1/model '"precision":"\(f32\|bf16\)"'
get_has /openapi.json '"openapi"'

# The README examples, as written.
curl -fsS -F image=@frame.png -F boxes=@boxes.json "$URL/v1/frames" > multipart.json || fail "multipart frame"
grep -q '"caption"' multipart.json || fail "multipart frame: no caption in $(cat multipart.json)"
curl -fsS -H 'Content-Type: application/json' \
     -d "{\"image\": \"$(base64 -w0 frame.png)\", \"boxes\": $(cat boxes.json), \"seq\": 7}" \
     "$URL/v1/frames" > json.json || fail "JSON frame"
grep -q '"seq":7' json.json || fail "JSON frame: seq not echoed in $(cat json.json)"

# A documented error.
code=$(curl -sS -o bad.json -w '%{http_code}' -F image=@frame.png \
     -F 'boxes=[{"label":"kidney","box":[0,0,99,47]}]' "$URL/v1/frames")
[ "$code" = 422 ] && grep -q '"field":"boxes\[0\].box"' bad.json || fail "out-of-frame box: $code $(cat bad.json)"

get_has /metrics 'surgscene_frames_processed_total{result="ok"} 2'

# Session reports (README "Session reports").
for seq in 0 1 2 3; do
    curl -fsS -F image=@frame.png -F boxes=@boxes.json -F session=or-3 -F seq=$seq -F time_ms=$((seq * 40)) "$URL/v1/frames" > /dev/null \
        || fail "frame $seq of session or-3"
done
curl -fsS -F image=@frame.png -F boxes=@boxes.json -F session=gone-1 "$URL/v1/frames" > /dev/null || fail "frame of gone-1"
get_has /v1/sessions '"id":"or-3"'
get_has '/v1/sessions/or-3?limit=100' '"frames_processed":4'
get_has /v1/sessions/or-3/report '"clock":"client"'
get_has '/v1/sessions/or-3/report?format=md&open_frames=2&close_frames=3' '# Session report: or-3'
get_has '/v1/sessions/or-3/report?format=html' '<svg'
curl -fsS -X DELETE "$URL/v1/sessions/gone-1" > deleted.json && grep -q '"deleted_frames":1' deleted.json || fail "DELETE gone-1: $(cat deleted.json)"
code=$(curl -sS -o nf.json -w '%{http_code}' "$URL/v1/sessions/gone-1")
[ "$code" = 404 ] && grep -q session_not_found nf.json || fail "deleted session: $code $(cat nf.json)"

kill -TERM "$PID"
wait "$PID" || fail "server exited with $? after SIGTERM"
"$BIN" report or-3 --data-dir "$WORK/data" --format md > report.md && grep -q '4 processed' report.md || fail "offline report: $(cat report.md)"
echo "smoke test passed"
