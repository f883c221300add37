"""`lumen_servo`: classical pixel-only visual-servoing baseline (no learnable weights).

Only the config is imported here (cheap, registers `--policy.type=lumen_servo`); LeRobot imports
`modeling_lumen_servo` / `processor_lumen_servo` by naming convention when it builds the policy.
"""

from .configuration_lumen_servo import LumenServoConfig

__all__ = ["LumenServoConfig"]
