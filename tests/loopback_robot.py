"""A simulated two-joint arm with one camera, as a LeRobot `Robot`, for LeRobot's own robot client
(`RobotClient`) to drive through the policy server: each action sets the joints' positions, which
the next observation reads back; the camera sees the positions as a brightness. With `record_file`,
each action it receives is appended there as a JSON line (a robot in another process: lerobot-rollout)."""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

JOINTS = ("shoulder.pos", "elbow.pos")
CAMERA = (48, 64, 3)


@RobotConfig.register_subclass("cr_loopback_arm")
@dataclass(kw_only=True)
class LoopbackArmConfig(RobotConfig):
    calibration_dir: Path | None = None
    record_file: Path | None = None


class LoopbackArm(Robot):
    config_class = LoopbackArmConfig
    name = "cr_loopback_arm"

    def __init__(self, config: LoopbackArmConfig):
        super().__init__(config)
        self.config = config
        self.positions = dict.fromkeys(JOINTS, 0.0)
        self.sent: list[dict] = []  # every action the client sent, in order
        self.connected = False

    @property
    def observation_features(self) -> dict:
        return dict.fromkeys(JOINTS, float) | {"front": CAMERA}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(JOINTS, float)

    @property
    def is_connected(self) -> bool:
        return self.connected

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict:
        brightness = int(np.clip(128 + 50 * self.positions["shoulder.pos"], 0, 255))
        return dict(self.positions) | {"front": np.full(CAMERA, brightness, np.uint8)}

    def send_action(self, action: dict) -> dict:
        self.sent.append(dict(action))
        if self.config.record_file is not None:
            with open(self.config.record_file, "a") as file:
                file.write(json.dumps({name: float(action[name]) for name in JOINTS}) + "\n")
        self.positions = {name: float(action[name]) for name in JOINTS}
        return action

    def disconnect(self) -> None:
        self.connected = False
