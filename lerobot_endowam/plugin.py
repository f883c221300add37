"""The plugin's registrations with LeRobot's draccus registries, in one place.

`register()` imports the modules whose class definitions register the `endoscope` env config
(`--env.type=endoscope`) and the `endowam` / `lumen_servo` policy configs (`--policy.type=...`).
LeRobot's plugin discovery imports `lerobot_policy_endowam`, which calls it; code in this package
that resolves a policy or env type by its name calls it first. Importing `lerobot_endowam` alone
registers nothing and imports no LeRobot, so commands that need only the env and the expert
(`endowam-expert`) start without LeRobot's long imports.
"""


def register() -> None:
    """Register the env and policy configs (idempotent: Python imports each module once)."""
    import lerobot_env_endoscope.config  # noqa: F401  (EnvConfig "endoscope")

    from .policies.endowam import configuration_endowam  # noqa: F401  (PreTrainedConfig "endowam")
    from .policies.lumen_servo import configuration_lumen_servo  # noqa: F401  (PreTrainedConfig "lumen_servo")
