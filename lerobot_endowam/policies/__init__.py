"""The plugin's policies, one subpackage each as in LeRobot's `lerobot/policies/` (`endowam`,
`lumen_servo`); `configuration_*` / `modeling_*` / `processor_*` are found by LeRobot's naming
convention. Nothing is imported here: `lerobot_endowam.plugin.register()` registers the configs.
"""
