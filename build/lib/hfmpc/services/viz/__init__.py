"""Remote visualization: live Foxglove WebSocket channels from the Zenoh traffic (`python -m hfmpc.services.viz`), and
PNG figures of a recorded flight (`hfmpc plot`). The library modules import no Zenoh."""
