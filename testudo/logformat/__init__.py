"""The record's format, below the wire: keys and MCAP topics (names), the MCAP writer and
its segments (mcap_log), the Foxglove channels derived from a run (foxglove) and their
schemas. The recorder, the analysis and the replay share it; it loads no Zenoh.
"""
