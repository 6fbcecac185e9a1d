"""The live transport: body-stream frames over Zenoh (kinfuse/<rig>/<sensor>/bodies, ...).

Beside io/ (one format, read from the network instead of a file), below the subcommands:
`keys` names the key expressions and checks names, `session` opens a Zenoh session from
--listen/--connect, `wire` turns payloads into headers and frames (the body-stream JSONL
format and its one parser), `publisher` publishes one sensor, `replay` paces recorded streams
onto the network. zenoh itself is imported only inside `session.open_session`.
"""
