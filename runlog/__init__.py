"""The run log: one MCAP file per run, written by a child process, and its reader."""
