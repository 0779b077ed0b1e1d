"""MCAP files of bus messages: the recorder's output, replay's input, demonstration datasets."""

from common.mcaplog.reader import LogMessage, LogReader, read_messages
from common.mcaplog.writer import LogWriter, recover

__all__ = ["LogMessage", "LogReader", "LogWriter", "read_messages", "recover"]
