"""The operator console (`locokit console`): a terminal UI over the bus, with an optional gamepad.

`link` is the bus side (heartbeat thread, requests, operator role), `twist` the ramp and limits,
`gamepad` the hold-to-run pad, `view` the rendering, `app` the textual UI that ties them together.
"""
