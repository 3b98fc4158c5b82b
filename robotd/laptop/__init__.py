"""Operator tools on the laptop: watch, trial, record, replay, plot.

They talk to the daemon only through the wire contract (docs/messages.md) over Zenoh,
so they work against ``robotd sim`` on the same machine and against the Pi alike.
`robotd.laptop.mcapio` owns the recording format (MCAP with JSON-schema channels).
"""
