"""EndoWAM LeRobot plugin.

Importing it registers, with LeRobot's draccus registries, the `endoscope` env config
(`--env.type=endoscope`) and the `endowam` and `lumen_servo` policy configs
(`--policy.type=endowam`, `--policy.type=lumen_servo`).
"""

import lerobot_env_endoscope.config  # noqa: F401  (registers EnvConfig "endoscope")

from .policies.endowam import configuration_endowam  # noqa: F401  (registers PreTrainedConfig "endowam")
from .policies.lumen_servo import configuration_lumen_servo  # noqa: F401  (registers PreTrainedConfig "lumen_servo")
