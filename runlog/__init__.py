"""The run log: one MCAP file per run, written by a child process, and its reader.

The public API (import it from here): :class:`McapLogger` and :class:`Field`
to write; :func:`read_log`, :func:`read_ticks`, :func:`read_json_channel`,
:func:`read_attachments`, :func:`read_metadata` to read.
"""
from runlog.writer import (Field, HYBRID_TICK_FIELDS, LogContents, McapLogger, McapWriterError, NotMcapError,
                           hybrid_tick_fields, parse_schema, read_attachments, read_json_channel, read_log,
                           read_metadata, read_ticks, schema_text)

__all__ = ["Field", "HYBRID_TICK_FIELDS", "LogContents", "McapLogger", "McapWriterError", "NotMcapError",
           "hybrid_tick_fields", "parse_schema", "read_attachments", "read_json_channel", "read_log",
           "read_metadata", "read_ticks", "schema_text"]
