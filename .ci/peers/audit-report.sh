#!/usr/bin/env bash
# Peer test: Debian's headless Chromium renders `usvla audit report`'s page of a demo session.
# - the DOM Chromium builds shows every figure of `usvla audit summary` (the same numbers, at
#   the precision shown) and the fingerprint and verdict of `usvla audit verify`;
# - a screenshot is a real PNG of the window's size, not blank, with the green VERIFIED banner
#   at the top and the ultrasound frames drawn; a tampered copy's page shows the red banner
#   and no VERIFIED claim;
# - the page prints to a PDF of more than one page.
# Needs /usr/bin/chromium (installed with apt-get when missing) and python3 (stdlib only).
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
USVLA="$CARGO_TARGET_DIR/release/usvla"
[ -x "$USVLA" ] || { echo "audit-report peer: $USVLA missing; run cargo build --release --workspace" >&2; exit 1; }
if [ ! -x /usr/bin/chromium ]; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends chromium > /dev/null
fi

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
"$USVLA" demo --out "$work/logs" > "$work/demo.txt"
log="$(ls "$work"/logs/*.mcap)"
"$USVLA" audit summary "$log" > "$work/summary.json"
"$USVLA" audit verify "$log" > "$work/verify.json" 2> /dev/null
"$USVLA" audit report "$log" --out "$work/report.html" > /dev/null 2> "$work/report.txt"
python3 - "$log" "$work/tampered.mcap" <<'PY'
import sys
data = bytearray(open(sys.argv[1], "rb").read())
data[len(data) // 2] ^= 0x20
open(sys.argv[2], "wb").write(data)
PY
set +e; "$USVLA" audit report "$work/tampered.mcap" --out "$work/tampered.html" > /dev/null 2>&1; code=$?; set -e
[ "$code" = 3 ] || { echo "FAILED: the tampered log's report exited $code, expected 3"; exit 1; }

chrome() {
  chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --user-data-dir="$(mktemp -d -p "$work")" "$@" 2> /dev/null
}
started=$(date +%s.%N)
chrome --dump-dom "file://$work/report.html" > "$work/dom.html"
chrome --hide-scrollbars --window-size=1024,1800 --screenshot="$work/shot.png" "file://$work/report.html" > /dev/null
chrome --no-pdf-header-footer --print-to-pdf="$work/report.pdf" "file://$work/report.html" > /dev/null
rendered=$(date +%s.%N)
chrome --dump-dom "file://$work/tampered.html" > "$work/tampered-dom.html"
chrome --hide-scrollbars --window-size=1024,400 --screenshot="$work/tampered.png" "file://$work/tampered.html" > /dev/null

python3 - "$work" <<'PY'
import html.parser, json, struct, sys, zlib

work = sys.argv[1]
summary = json.load(open(f"{work}/summary.json"))
verify = json.load(open(f"{work}/verify.json"))

GROUPS = ("interventions_per_constraint", "fallbacks_per_reason", "time_per_state_s")

class Page(html.parser.HTMLParser):
    """The text of every element keyed data-summary or data-verify, the banner's text, and
    the figures and inline frames."""
    def __init__(self, path):
        super().__init__()
        self.pending, self.shown, self.svg, self.images = [], {}, 0, 0
        self.banner, self.in_banner = "", False
        self.feed(open(path).read())
    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.svg += tag == "svg"
        self.images += tag == "img" and a.get("src", "").startswith("data:image/png;base64,")
        self.in_banner |= a.get("id") == "verification"
        for key in ("data-summary", "data-verify"):
            if key in a:
                self.pending.append(((key, a[key]), float(a.get("data-scale", 1))))
    def handle_endtag(self, tag):
        self.in_banner &= tag != "div"
    def handle_data(self, text):
        if self.in_banner:
            self.banner += text
        if self.pending:
            key, scale = self.pending.pop()
            self.shown[key] = (text.strip(), scale)

def summary_value(key):
    group, _, name = key.partition(".")
    v = summary[group][name] if group in GROUPS else summary[key]
    return len(v) if isinstance(v, list) else v

page = Page(f"{work}/dom.html")

failures = []
def check(ok, what):
    if not ok:
        failures.append(what)

numbers = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
wanted = {k for k, v in summary.items() if numbers(v) and not k.startswith("robot_time_")}
wanted |= {"faults"} | {f"{g}.{name}" for g in GROUPS for name in summary[g]}
for key in sorted(wanted):
    text, scale = page.shown.get(("data-summary", key), ("", 1.0))
    want = summary_value(key)
    decimals = len(text.split(".")[1]) if "." in text else 0
    if isinstance(want, int):
        check(text == str(want), f"{key}: page {text!r}, summary {want!r}")
    else:
        close = decimals > 0 and abs(float(text) - want * scale) <= 0.5 * 10 ** -decimals + 1e-9
        check(close, f"{key}: page {text!r}, summary {want!r}")
check(page.shown.get(("data-verify", "status"), ("",))[0] == "verified", "status verified")
check(page.shown.get(("data-verify", "public_key_fingerprint"), ("",))[0] == verify["public_key_fingerprint"],
      "the fingerprint of audit verify")
check(page.banner.strip().startswith("VERIFIED"), f"banner {page.banner[:60]!r}")
check(page.svg >= 5, f"{page.svg} figures")
check(page.images >= 2, f"{page.images} ultrasound frames")

tampered = Page(f"{work}/tampered-dom.html")
check(tampered.banner.strip().startswith("NOT VERIFIED"), f"tampered banner {tampered.banner[:60]!r}")
dom = open(f"{work}/tampered-dom.html").read()
claims = [i for i in range(len(dom)) if dom.startswith("VERIFIED", i) and not dom[:i].endswith("NOT ")]
check(not claims, "a VERIFIED claim on the tampered page")

def pixels(path):
    """Width, height and rows of (r, g, b) tuples of an 8-bit RGB or RGBA PNG."""
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    at, idat = 8, b""
    while at < len(data):
        n, kind = struct.unpack(">I4s", data[at:at + 8])
        body = data[at + 8:at + 8 + n]
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", body[:10])
        elif kind == b"IDAT":
            idat += body
        at += 12 + n
    assert depth == 8 and colour in (2, 6), (depth, colour)
    bpp, raw, rows, prev, pos = 3 if colour == 2 else 4, zlib.decompress(idat), [], None, 0
    stride = w * bpp
    prev = bytearray(stride)
    for _ in range(h):
        f, line = raw[pos], bytearray(raw[pos + 1:pos + 1 + stride])
        pos += 1 + stride
        for x in range(stride):
            a = line[x - bpp] if x >= bpp else 0
            b, c = prev[x], prev[x - bpp] if x >= bpp else 0
            if f == 1: line[x] = (line[x] + a) & 255
            elif f == 2: line[x] = (line[x] + b) & 255
            elif f == 3: line[x] = (line[x] + (a + b) // 2) & 255
            elif f == 4:
                p, pa, pb, pc = a + b - c, abs(b - c), abs(a - c), abs(a + b - 2 * c)
                line[x] = (line[x] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        rows.append([tuple(line[i:i + 3]) for i in range(0, stride, bpp)])
        prev = line
    return w, h, rows

w, h, rows = pixels(f"{work}/shot.png")
check((w, h) == (1024, 1800), f"screenshot {w}x{h}")
flat = [p for row in rows for p in row]
white = sum(p == (255, 255, 255) for p in flat) / len(flat)
check(0.3 < white < 0.97, f"screenshot {white:.0%} white")
top = [p for row in rows[:160] for p in row]
check(sum(p == (0xe7, 0xf5, 0xe9) for p in top) > 20000, "the green banner at the top")
_, _, bad = pixels(f"{work}/tampered.png")
bad_top = [p for row in bad[:160] for p in row]
check(sum(p == (0xfd, 0xe2, 0xe1) for p in bad_top) > 20000, "the red banner at the top of the tampered page")
check(not any(p == (0xe7, 0xf5, 0xe9) for p in bad_top), "no green on the tampered page")

pdf = open(f"{work}/report.pdf", "rb").read()
pages = pdf.count(b"/Type /Page") - pdf.count(b"/Type /Pages")
check(pdf.startswith(b"%PDF-") and len(pdf) > 50_000 and pages >= 2, f"PDF {len(pdf)} bytes, {pages} pages")

if failures:
    print("FAILED:\n  " + "\n  ".join(failures))
    sys.exit(1)
print(f"chromium DOM: {len(wanted)} summary figures, the fingerprint and the verdict as shown; "
      f"screenshot {w}x{h}, {1 - white:.0%} drawn; PDF {pages} pages, {len(pdf) // 1024} KB")
PY
echo "$(cut -d: -f1 "$work/report.txt"); chromium: DOM, screenshot and PDF in $(python3 -c "print(f'{$rendered - $started:.1f}')") s"
echo "usvla audit report in headless chromium: 1 passed, 0 failed"
