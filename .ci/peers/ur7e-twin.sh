#!/usr/bin/env bash
# Peer test: the `ur-rtde` Python package (receive interface with an explicit list and with its
# defaults, IO interface, dashboard client) against `usvla twin serve`. ur_rtde always uses port
# 30004, so the twin runs on its default ports (RTDE 30004, secondary 30002, dashboard 29999);
# they must be free. UR's own Python client (UniversalRobots/RTDE_Python_Client_Library) is not
# on PyPI, so the recipe of every output variable goes through ur_rtde's receive interface with
# an explicit list of every variable ur_rtde can parse.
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
grep -q '"rtde":"127.0.0.1:30004"' "$LOG" || { echo "ur7e-twin peer: twin did not start on 30004" >&2; cat "$LOG" >&2; exit 1; }

timeout 60 .venv/bin/python - <<'PY'
import math, time
import rtde_receive, rtde_io, dashboard_client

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

def close(a, b, tol=1e-9):
    return all(abs(x - y) <= tol for x, y in zip(a, b)) if isinstance(a, list) else abs(a - b) <= tol

def until(what, f, timeout=2.0):
    end = time.time() + timeout
    while time.time() < end:
        if f():
            return
        time.sleep(0.01)
    raise AssertionError("timed out waiting for " + what)

# The receive interface with its default variables (no list), as most users start it: 41
# outputs and ur_rtde's own registers, every one served.
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
assert r.isConnected()
time.sleep(0.3)
assert close(r.getActualQ(), expect_q) and close(r.getTargetQ(), expect_q)
cur = r.getActualCurrent()
# Gravity loads shoulder and elbow (a few amperes), not the base joint (vertical axis).
assert abs(cur[0]) < 1e-6 and all(0.3 < abs(c) < 10.0 for c in cur[1:3]), cur
assert close(r.getTargetCurrent(), cur, 1e-6) and close(r.getJointControlOutput(), cur, 1e-6)
assert abs(r.getTargetMoment()[1]) > 5.0, r.getTargetMoment()
assert r.getJointTemperatures() == [35.0] * 6
assert r.getActualMainVoltage() == 48.0 and r.getActualRobotVoltage() == 48.0
assert r.getActualJointVoltage() == [48.0] * 6
assert 0.5 < r.getActualRobotCurrent() < 5.0, r.getActualRobotCurrent()
assert close(r.getPayload(), 0.4) and close(r.getPayloadCog(), [0.0, 0.0, 0.08])
assert r.getPayloadInertia()[2] == 0.0 and r.getPayloadInertia()[0] > 0.0
acc = r.getActualToolAccelerometer()
assert abs(math.sqrt(sum(a * a for a in acc)) - 9.81) < 1e-6, acc
assert r.getActualMomentum() == 0.0 and r.getTargetQdd() == [0.0] * 6
assert r.getActualDigitalInputBits() == 0 and r.getActualDigitalOutputBits() == 0
assert close(r.getStandardAnalogOutput0(), 0.004) and r.getStandardAnalogInput0() == 0.0
assert r.getActualExecutionTime() > 0.0 and r.getJointMode() == [253] * 6
assert not r.isProtectiveStopped() and r.getSafetyStatusBits() == 1

# The IO interface's input recipes (its registers 18-23, below the control program's 24-30)
# live beside the receive interface; what it sets comes back in the outputs.
io = rtde_io.RTDEIOInterface("127.0.0.1")
assert io.setStandardDigitalOut(3, True)
until("standard output 3", lambda: r.getActualDigitalOutputBits() == 1 << 3)
assert r.getDigitalOutState(3) and not r.getDigitalOutState(2)
assert io.setConfigurableDigitalOut(2, True) and io.setToolDigitalOut(1, True)
until("configurable 2 and tool 1", lambda: r.getActualDigitalOutputBits() == 1 << 3 | 1 << 10 | 1 << 17)
assert io.setAnalogOutputVoltage(1, 0.5)
until("analog output 1 at 5 V", lambda: close(r.getStandardAnalogOutput1(), 5.0))
assert io.setSpeedSlider(0.5)
until("speed slider 0.5", lambda: r.getTargetSpeedFraction() == 0.5)
assert io.setSpeedSlider(1.0) and io.setStandardDigitalOut(3, False)
until("standard output 3 off", lambda: r.getActualDigitalOutputBits() == 1 << 10 | 1 << 17)
io.disconnect()
r.disconnect()

# One recipe of every output variable ur_rtde 1.6.5 can parse, registers included. It has no
# parser for elbow_position and elbow_velocity (VECTOR3D in UR's guide): with them in a recipe it
# misreads every later field, so they are left out here (the crate's tests check them).
every = ("timestamp target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
         "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
         "target_TCP_pose target_TCP_speed actual_digital_input_bits joint_temperatures "
         "actual_execution_time robot_mode joint_mode safety_mode actual_tool_accelerometer "
         "speed_scaling target_speed_fraction actual_momentum actual_main_voltage "
         "actual_robot_voltage actual_robot_current actual_joint_voltage "
         "actual_digital_output_bits runtime_state "
         "robot_status_bits safety_status_bits standard_analog_input0 standard_analog_input1 "
         "standard_analog_output0 standard_analog_output1 output_bit_registers0_to_31 "
         "output_bit_registers32_to_63 ft_raw_wrench payload payload_cog payload_inertia").split()
every += ["output_int_register_%d" % i for i in range(48)]
every += ["output_double_register_%d" % i for i in range(48)]
r = rtde_receive.RTDEReceiveInterface("127.0.0.1", 500.0, every)
assert r.isConnected()
time.sleep(0.2)
assert close(r.getActualQ(), expect_q) and r.getPayload() == 0.4 and r.getSafetyStatusBits() == 1
assert close(r.getPayloadCog(), [0.0, 0.0, 0.08]) and r.getActualMainVoltage() == 48.0
# The IO interface set analog output 1 to 5 V above; the controller keeps it.
assert r.getFtRawWrench() == [0.0] * 6 and close(r.getStandardAnalogOutput1(), 5.0)
# ur_rtde parses every register but its getters reach only 12-19 (lower range).
assert r.getOutputIntRegister(12) == 0 and r.getOutputDoubleRegister(19) == 0.0
t0 = r.getTimestamp(); time.sleep(0.2)
assert r.getTimestamp() > t0
r.disconnect()
print("ur7e-twin peer: ur_rtde's default receive recipe, IO interface and a recipe of %d outputs agree with the twin" % len(every))

d = dashboard_client.DashboardClient("127.0.0.1")
d.connect()
assert d.robotmode() == "Robotmode: RUNNING", d.robotmode()
assert d.safetystatus() == "Safetystatus: NORMAL"
d.disconnect()
print("ur7e-twin peer: ur_rtde receive interface and dashboard client agree with the twin")
PY
