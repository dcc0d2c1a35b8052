"""LeRobot 0.6's own deploy CLI, `lerobot-rollout`, driving CR on a simulated robot (the loopback arm,
installed beside the venv as a third-party robot plugin), in sync and RTC inference: a genuine
checkpoint's actions reach the robot, each within its bound; a checkpoint whose policy acts far
outside its action statistics reaches it with none."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tiny import save_checkpoint

TESTS = Path(__file__).parent
PLUGIN = "lerobot_robot_cr_loopback"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """The loopback arm as a `lerobot_robot_*` distribution on PYTHONPATH, as a community robot
    plugin installs beside a venv: LeRobot's `register_third_party_plugins` imports it."""
    root = tmp_path_factory.mktemp("plugins")
    (root / PLUGIN).mkdir()
    (root / PLUGIN / "__init__.py").write_text(
        f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nfrom loopback_robot import LoopbackArm, LoopbackArmConfig  # noqa\n"
    )
    (root / f"{PLUGIN}-0.1.dist-info").mkdir()
    (root / f"{PLUGIN}-0.1.dist-info" / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {PLUGIN}\nVersion: 0.1\n")
    return root


def rollout(checkpoint, inference: str, plugin_path, tmp_path) -> tuple[int, str, list[dict]]:
    """lerobot-rollout for 3 s at 10 fps: its exit status, its log and the actions the robot got."""
    sent = tmp_path / f"sent_{checkpoint.name}_{inference}.jsonl"
    command = [
        str(Path(sys.executable).with_name("lerobot-rollout")),
        "--robot.type=cr_loopback_arm",
        f"--robot.record_file={sent}",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        f"--inference.type={inference}",
        "--fps=10",
        "--duration=3",
        "--task=reach",
        "--return_to_initial_position=false",  # the robot then gets the policy's actions only
    ]
    env = {"PYTHONPATH": str(plugin_path), "PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1"}
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180)
    actions = [json.loads(line) for line in sent.read_text().splitlines()] if sent.exists() else []
    return done.returncode, done.stdout + done.stderr, actions


@pytest.mark.parametrize("inference", ["sync", "rtc"])
def test_lerobot_rollout_drives_cr_within_its_bound(inference, plugin_path, tmp_path):
    genuine, biased = tmp_path / "genuine", tmp_path / "biased"
    save_checkpoint(genuine)  # actions within [-12, 12]: min/max ±10, margin 0.1
    save_checkpoint(biased, action_bias=1e3)
    code, log, actions = rollout(genuine, inference, plugin_path, tmp_path)
    assert code == 0 and len(actions) >= 5, log[-3000:]
    assert all(abs(value) <= 12 for action in actions for value in action.values())
    code, log, actions = rollout(biased, inference, plugin_path, tmp_path)
    assert actions == [], log[-3000:]
    assert "16 of 16 actions of the chunk are not finite or lie outside the checkpoint's action bound" in log
