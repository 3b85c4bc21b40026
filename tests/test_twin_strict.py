"""The twin as strict as the G1: every LocoClient method answered as the robot answers it (0 or
a documented G1 code, never 3203 or a timeout) and logged with its code; the FSM rules, the
speed limit, the topics and the filled lowstate. The SDK's own client over real DDS on loopback."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest

from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin, wait_at_rest, wait_until

#: The codes the twin may answer: 0, the G1 loco codes, the SDK's parameter error.
DOCUMENTED = {0, 7301, 7302, 7303, 3204}


class _Count:
    """Latest sample and count of a topic (the SDK's subscriber)."""

    def __init__(self, topic: str, msg_type) -> None:
        from unitree_sdk2py.core.channel import ChannelSubscriber

        self.msg, self.count = None, 0
        self._lock = threading.Lock()
        self._sub = ChannelSubscriber(topic, msg_type)
        self._sub.Init(self._on, 1)

    def _on(self, msg) -> None:
        with self._lock:
            self.msg, self.count = msg, self.count + 1


@pytest.fixture(scope="module")
def strict(tmp_path_factory):
    require_sdk()
    from unitree_sdk2py.core.channel import ChannelFactoryInitialize
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient
    from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_
    from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowState_

    from traj_vln_mj.twin_api import fsm_state_type

    proc = start_twin(tmp_path_factory.mktemp("strict"), "plain_room", "--start", "2", "2", "0")
    try:
        ChannelFactoryInitialize(DOMAIN, IFACE)
        client = LocoClient()
        client.SetTimeout(3.0)
        client.Init()
        topics = {
            "odom": _Count("rt/odommodestate", SportModeState_),
            "lf": _Count("rt/lf/odommodestate", SportModeState_),
            "low": _Count("rt/lowstate", LowState_),
            "fsm": _Count("rt/sportmodestate", fsm_state_type()),
        }
        assert wait_until(lambda: all(t.msg is not None for t in topics.values()), 10.0)
        yield proc, client, topics
        for sub in topics.values():  # their callbacks would load the GIL of later test modules
            sub._sub.Close()
    finally:
        proc.stop()


def _logged(proc, call) -> tuple[object, list[dict]]:
    """Run ``call()``; its return value and the log lines it added (waited for, bounded)."""
    n0 = len(proc.commands())
    got = call()
    assert wait_until(lambda: len(proc.commands()) > n0, 5.0), "not in commands.jsonl"
    return got, proc.commands()[n0:]


def test_every_loco_client_method_is_answered_and_logged_with_its_code(strict):
    proc, c, topics = strict
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient

    plan = [  # (method, args, expected code of each API call it makes)
        ("Damp", (), [0]),
        ("ZeroTorque", (), [0]),
        ("SetFsmId", (500,), [7302]),  # zero torque then walk: refused, nothing moves
        ("Move", (0.3, 0.0, 0.0), [7301]),  # not walking
        ("Damp", (), [0]),
        ("Squat2StandUp", (), [0]),
        ("StandUp2Squat", (), [0]),
        ("Lie2StandUp", (), [0]),
        ("Sit", (), [0]),
        ("Squat2StandUp", (), [0]),
        ("Start", (), [0]),
        ("HighStand", (), [0]),
        ("LowStand", (), [0]),
        ("SetStandHeight", (0.78,), [0]),
        ("BalanceStand", (1,), [0]),
        ("SetBalanceMode", (0,), [0]),
        ("SetBalanceMode", (7,), [3204]),
        ("WaveHand", (), [0]),
        ("WaveHand", (True,), [0]),
        ("ShakeHand", (0,), [0]),
        ("ShakeHand", (1,), [0]),
        ("SetTaskId", (9,), [7303]),
        ("SetFsmId", (500,), [0]),
        ("SetVelocity", (0.2, 0.0, 0.0, 0.5), [0]),
        ("StopMove", (), [0]),
        ("Move", (0.0, 0.0, 0.0), [0]),
        ("SetFsmId", (4,), [0]),
        ("SetFsmId", (500,), [0]),
    ]
    public = {m for m in vars(LocoClient) if not m.startswith("_") and m != "Init"}
    assert public == {name for name, _, _ in plan}  # a new SDK method fails here
    for name, args, expected in plan:
        got, lines = _logged(proc, lambda name=name, args=args: getattr(c, name)(*args))
        codes = [line["code"] for line in lines if "name" in line]
        assert codes == expected, (name, lines)
        if got is not None:  # the setters return the code; the wrappers return None
            assert got == expected[-1], name
    for api in (7001, 7002, 7003, 7004, 7005, 7006, 7103):
        parameter = json.dumps({"data": 0.1}) if api == 7103 else "{}"
        (code, data), lines = _logged(proc, lambda api=api, p=parameter: c._Call(api, p))
        assert code == 0 and lines[-1]["code"] == 0 and lines[-1]["api"] == api
        if api != 7103:
            json.loads(data)["data"]
    rows = proc.commands()
    served = {r["name"] for r in rows if "name" in r}
    from traj_vln_mj.twin_api import loco_apis

    assert {a.name for a in loco_apis()} <= served
    assert {r["code"] for r in rows if "code" in r} <= DOCUMENTED  # never 3203, no timeout
    assert json.loads(c._Call(7005, "{}")[1])["data"] == pytest.approx(0.78)
    # the FSM state topic (20 Hz) shows the last SetFsmId(500) at its next message
    assert wait_until(lambda: topics["fsm"].msg.fsm_id == 500, 3.0), topics["fsm"].msg


def test_a_fast_move_is_limited_and_nan_is_refused_without_breaking_the_log(strict):
    proc, c, topics = strict
    assert c._Call(7001, "{}")[0] == 0
    if json.loads(c._Call(7001, "{}")[1])["data"] != 500:
        assert c.SetFsmId(1) == 0 and c.SetFsmId(706) == 0 and c.SetFsmId(500) == 0
    p0 = np.array(topics["odom"].msg.position[:2])
    n0 = len(proc.commands("SetVelocity"))
    c.Move(2.0, 0.0, 0.0, True)
    time.sleep(1.5)
    c.StopMove()
    odom = topics["odom"]
    assert wait_at_rest(lambda: odom.msg.position[:2], 10.0), "the twin did not stop"
    moved = float(np.linalg.norm(np.array(topics["odom"].msg.position[:2]) - p0))
    sent = proc.commands("SetVelocity")[n0:]
    logged = sent[-1]["time"] - sent[0]["time"]
    assert moved == pytest.approx(0.8 * logged, abs=0.05)  # 0.8 m/s, not 2.0
    assert sent[0]["note"] == "walked [0.8, 0.0, 0.0]"
    assert c.SetVelocity(math.nan, 0.0, 0.0) == 3204
    text = (proc.out_dir / "commands.jsonl").read_text()
    rows = [json.loads(line, parse_constant=lambda k: pytest.fail(k)) for line in text.splitlines()]
    assert rows[-1]["code"] == 3204 and isinstance(rows[-1]["params"], str)


def test_lowstate_is_filled_and_every_topic_comes(strict):
    proc, c, topics = strict
    from traj_vln_mj.twin_api import G1_MODE_MACHINE

    counts = {k: t.count for k, t in topics.items()}
    assert wait_until(lambda: all(t.count > counts[k] for k, t in topics.items()), 5.0)
    if json.loads(c._Call(7001, "{}")[1])["data"] != 500:
        assert c.SetFsmId(1) == 0 and c.SetFsmId(706) == 0 and c.SetFsmId(500) == 0
    c.Move(0.4, 0.0, 0.0, True)
    try:
        assert wait_until(
            lambda: max(abs(topics["low"].msg.motor_state[i].dq) for i in range(12)) > 0.05, 5.0
        )
    finally:
        c.StopMove()
    msg = topics["low"].msg
    assert msg.mode_machine == G1_MODE_MACHINE
    assert all(msg.motor_state[i].motorstate == 0 for i in range(29))
    proc.fault(motor=3, word=5)
    assert wait_until(lambda: topics["low"].msg.motor_state[3].motorstate == 5, 5.0)
    proc.fault(motor=3, word=0)
    assert wait_until(lambda: topics["low"].msg.motor_state[3].motorstate == 0, 5.0)


def test_an_arm_task_moves_the_arm_the_cameras_and_lowstate_see(strict):
    proc, c, topics = strict
    from traj_vln_mj.robot.constants import G1

    if json.loads(c._Call(7001, "{}")[1])["data"] != 500:
        assert c.SetFsmId(1) == 0 and c.SetFsmId(706) == 0 and c.SetFsmId(500) == 0
    slot = G1.JOINT_NAMES.index("right_shoulder_pitch_joint")
    stand = G1.STAND_JOINT_POSITIONS.get("right_shoulder_pitch_joint", 0.0)
    # an earlier test's task (ShakeHand) may still be playing: it ends within its 3 s
    assert wait_until(lambda: abs(topics["low"].msg.motor_state[slot].q - stand) < 0.05, 3 * 3.0)
    _, lines = _logged(proc, c.WaveHand)
    assert [line["code"] for line in lines if "name" in line] == [0], lines
    lowest = [0.0]

    def raised() -> bool:
        q = topics["low"].msg.motor_state[slot].q
        lowest[0] = min(lowest[0], q - stand)
        return q < stand - 1.0

    assert wait_until(raised, 3 * 1.5), (lowest, lines, proc.commands()[-3:])
    assert topics["fsm"].msg.task_id == 0
    # the task ends after its 3 s: the arm is back at the stand pose
    assert wait_until(lambda: abs(topics["low"].msg.motor_state[slot].q - stand) < 0.05, 3 * 3.0)
