"""EndoWAM LeRobot plugin.

Importing this package registers nothing with LeRobot and imports no LeRobot: the registrations
(the `endoscope` env config, the `endowam` and `lumen_servo` policy configs) are made by
`lerobot_endowam.plugin.register()`, which LeRobot's plugin discovery runs through the entry
module `lerobot_policy_endowam`.
"""
