"""The Zenoh router of a routed deployment (docs/architecture.md): a Python Zenoh session in router mode with usrpwd
authentication and access control generated from the topic table (`roles`, `profiles`; `router` runs it)."""
