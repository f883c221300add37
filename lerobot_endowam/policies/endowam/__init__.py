"""`endowam`: the grounded World-Action Model (world model -> H -> action expert; grounding branches).

Only the config is imported here (cheap, registers `--policy.type=endowam`); LeRobot imports
`modeling_endowam` / `processor_endowam` by naming convention when it builds the policy.
"""

from .configuration_endowam import EndoWAMConfig

__all__ = ["EndoWAMConfig"]
