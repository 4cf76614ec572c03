"""Constants of the MCAP container itself (standard library only: the CLI's status path reads them)."""

#: The 8 bytes every MCAP file starts and ends with (MCAP spec, "Magic").
MCAP_MAGIC = b"\x89MCAP0\r\n"
