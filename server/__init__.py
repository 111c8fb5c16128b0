"""The rlps parameter-server service (`rlps server`)."""
