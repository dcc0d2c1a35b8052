"""Serve CR with LeRobot's async-inference policy server.

    python -m lerobot_policy_cr.policy_server --host=127.0.0.1 --port=8080 --fps=30

LeRobot's `python -m lerobot.async_inference.policy_server` accepts only the policy types in
its `SUPPORTED_POLICIES` and imports no plugin. This entry point imports the plugin, adds `cr`
to that list and starts the same server with the same flags; LeRobot's robot client then asks
for it with `--policy_type=cr --pretrained_name_or_path=<cr checkpoint>`.
"""

from lerobot.async_inference import constants, policy_server

import lerobot_policy_cr  # noqa: F401  registers the cr config and processor steps


def register_cr() -> None:
    if "cr" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("cr")


if __name__ == "__main__":
    register_cr()
    policy_server.serve()
