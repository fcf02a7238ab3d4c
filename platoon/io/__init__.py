"""I/O: message keys and schemas, the bus (interface, in-memory, Zenoh), MCAP recordings, the player."""
