#!/usr/bin/env bash
# Peer test: the `ur-rtde` Python package (receive interface and dashboard client) against
# `usvla twin serve`. ur_rtde's receive interface always uses port 30004, so the twin runs on its
# default ports (RTDE 30004, secondary 30002, dashboard 29999); they must be free.
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN="${CARGO_TARGET_DIR:-target}/release/usvla"
[ -x "$BIN" ] || cargo build --release -p supervisor --bin usvla
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -c "import rtde_receive" 2>/dev/null || .venv/bin/pip install -q "ur_rtde==1.6.5"

LOG="$(mktemp)"
"$BIN" twin serve > "$LOG" 2>&1 &
TWIN=$!
trap 'kill $TWIN 2>/dev/null || true; rm -f "$LOG"' EXIT
for _ in $(seq 100); do
  grep -q '"rtde"' "$LOG" && break
  kill -0 $TWIN 2>/dev/null || { cat "$LOG" >&2; exit 1; }
  sleep 0.1
done
grep -q '"rtde":"127.0.0.1:30004"' "$LOG" || { echo "hw-ur7e peer: twin did not start on 30004" >&2; cat "$LOG" >&2; exit 1; }

timeout 60 .venv/bin/python - <<'PY'
import math, time
import rtde_receive, dashboard_client

def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(4)]

def fk(q):
    # Universal Robots' published UR5e DH table (the UR7e shares it), written independently of
    # the twin, then the default probe tool: 0.035 m holder + 0.125 m probe along flange z.
    a = [0, -0.425, -0.3922, 0, 0, 0]
    d = [0.1625, 0, 0, 0.1333, 0.0997, 0.0996]
    al = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]
    t = [[float(i == j) for j in range(4)] for i in range(4)]
    for i in range(6):
        ct, st, ca, sa = math.cos(q[i]), math.sin(q[i]), math.cos(al[i]), math.sin(al[i])
        t = matmul(t, [[ct, -st * ca, st * sa, a[i] * ct], [st, ct * ca, -ct * sa, a[i] * st], [0, sa, ca, d[i]], [0, 0, 0, 1]])
    return matmul(t, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.16], [0, 0, 0, 1]])

def rotvec_to_matrix(r):
    th = math.sqrt(sum(x * x for x in r))
    if th < 1e-12:
        return [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    k = [x / th for x in r]
    c, s, v = math.cos(th), math.sin(th), 1 - math.cos(th)
    return [[c + k[0] * k[0] * v, k[0] * k[1] * v - k[2] * s, k[0] * k[2] * v + k[1] * s],
            [k[1] * k[0] * v + k[2] * s, c + k[1] * k[1] * v, k[1] * k[2] * v - k[0] * s],
            [k[2] * k[0] * v - k[1] * s, k[2] * k[1] * v + k[0] * s, c + k[2] * k[2] * v]]

r = rtde_receive.RTDEReceiveInterface("127.0.0.1", 500.0, ["timestamp", "actual_q", "actual_TCP_pose", "robot_mode", "safety_mode", "runtime_state"])
assert r.isConnected()
time.sleep(0.3)
q = r.getActualQ()
h = math.pi / 2
expect_q = [0.0, -h, h, -h, -h, 0.0]
assert all(abs(a - b) < 1e-9 for a, b in zip(q, expect_q)), q
pose = r.getActualTCPPose()
t = fk(q)
assert all(abs(pose[i] - t[i][3]) < 1e-6 for i in range(3)), (pose, t)
m = rotvec_to_matrix(pose[3:])
assert all(abs(m[i][j] - t[i][j]) < 1e-6 for i in range(3) for j in range(3)), (m, t)
assert r.getRobotMode() == 7 and r.getSafetyMode() == 1
t0 = r.getTimestamp(); time.sleep(0.5); t1 = r.getTimestamp()
assert 0.3 < t1 - t0 < 0.8, (t0, t1)
r.disconnect()
d = dashboard_client.DashboardClient("127.0.0.1")
d.connect()
assert d.robotmode() == "Robotmode: RUNNING", d.robotmode()
assert d.safetystatus() == "Safetystatus: NORMAL"
d.disconnect()
print("hw-ur7e peer: ur_rtde receive interface and dashboard client agree with the twin")
PY
