"""The smallest operator program: read the BPMs of a running linac_sim, set a
corrector, read the BPMs again (rclpy and the topics of msg_docs/topics.md).

    ros2 run clic_vacc linac_sim &          # or: linac_sim --ros-args -p machine:=A
    python examples/04_ros_client.py --corrector QD0001 --kick 2e-6

Steps (msg_docs/topics.md, "How to match a reading to a state"):
  1. /clic/layout (latched) names the BPMs and correctors;
     /clic/corrector/readback (latched) has the applied kicks and revision.
  2. A /clic/bpm/y message is [pulse_id, stamp_sec, stamp_nanosec, population,
     energy offset, scale_f, scale_d, corrector revision, energy offset mode,
     reading of BPM 0..n-1]: the layout's "state_fields" name the state part.
  3. Publish the full y kick array on /clic/corrector/y/setpoint [rad];
     wait for a readback with a higher revision echoing exactly those kicks.
  4. Use only BPM pulses with pulse_id >= the readback's applied_at_pulse_id
     and the new revision in their tag.
Only rclpy and std_msgs are needed; no clic_vacc import.
"""
import argparse
import json
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String

# QoS profiles of msg_docs/topics.md
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
COMMAND = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.BEST_EFFORT,
                    durability=DurabilityPolicy.VOLATILE)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--corrector", default="QD0001", help="corrector name from /clic/layout")
    p.add_argument("--kick", type=float, default=2e-6, help="vertical kick to add [rad]")
    p.add_argument("--timeout", type=float, default=60.0, help="longest wait for the machine [s]")
    a = p.parse_args(argv)

    rclpy.init()
    node = rclpy.create_node("example_operator")
    got = {"layout": None, "readback": None, "bpm": []}
    node.create_subscription(String, "/clic/layout", lambda m: got.update(layout=json.loads(m.data)), LATCHED)
    node.create_subscription(Float64MultiArray, "/clic/corrector/readback",
                             lambda m: got.update(readback=list(m.data)), LATCHED)
    node.create_subscription(Float64MultiArray, "/clic/bpm/y", lambda m: got["bpm"].append(list(m.data)), STREAM)
    setpoint = node.create_publisher(Float64MultiArray, "/clic/corrector/y/setpoint", COMMAND)

    def wait(what, predicate):
        deadline = time.monotonic() + a.timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {what} within {a.timeout} s: is linac_sim running (same ROS_DOMAIN_ID)?")
            rclpy.spin_once(node, timeout_sec=0.05)

    def pulse(revision, first_id=0):
        """The first BPM y pulse under the given corrector revision (and pulse id)."""
        got["bpm"].clear()
        wait("BPM pulse", lambda: any(b[7] == revision and b[0] >= first_id for b in got["bpm"]))
        return next(b for b in got["bpm"] if b[7] == revision and b[0] >= first_id)

    try:
        wait("layout and readback", lambda: got["layout"] and got["readback"])
        names = got["layout"]["corrector_names"]
        n_state = len(got["layout"]["state_fields"])  # state fields before the readings in a BPM message
        n = len(names)
        i = names.index(a.corrector)
        rb = got["readback"]
        revision, ky = rb[0], rb[2 + n:2 + 2 * n]
        before = pulse(revision)
        print(f"{len(got['layout']['bpm_names'])} BPMs, {n} correctors; revision {revision:.0f}, "
              f"pulse {before[0]:.0f}: BPM{0:04d} y = {before[n_state] * 1e6:.3f} um")

        ky = list(ky)
        ky[i] += a.kick
        setpoint.publish(Float64MultiArray(data=ky))
        wait("readback of the new kicks", lambda: got["readback"][0] > revision
             and got["readback"][2 + n:2 + 2 * n] == ky)
        new_revision, applied_at = got["readback"][0], got["readback"][1]
        after = pulse(new_revision, applied_at)
        diff = [(y1 - y0) * 1e6 for y0, y1 in zip(before[n_state:], after[n_state:])]
        j = max(range(len(diff)), key=lambda k: abs(diff[k]))
        print(f"set {a.corrector} y {ky[i] * 1e6:+.3f} urad: revision {new_revision:.0f} from pulse {applied_at:.0f}; "
              f"pulse {after[0]:.0f}: largest change {diff[j]:+.3f} um at BPM{j:04d}")
        return 0
    except TimeoutError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
