"""The MCAP episode-log contract: topics, JSON schemas, versions, the writer and the validator.

See ``docs/log-format.md`` for every topic and field with its unit and frame.
"""

from loopgap.logs.contract import (
    CLASSES,
    CONTRACT_VERSION,
    REQUIRED_TOPICS,
    TOPICS,
    TOPICS_BY_NAME,
    EpisodeMeta,
    TopicSpec,
)
from loopgap.logs.reader import LogContents, RawMessage, read_log
from loopgap.logs.validate import FileReport, validate_file, validate_files
from loopgap.logs.writer import BOX_FIELDS, EpisodeWriter

__all__ = [
    "BOX_FIELDS",
    "CLASSES",
    "CONTRACT_VERSION",
    "REQUIRED_TOPICS",
    "TOPICS",
    "TOPICS_BY_NAME",
    "EpisodeMeta",
    "EpisodeWriter",
    "FileReport",
    "LogContents",
    "RawMessage",
    "TopicSpec",
    "read_log",
    "validate_file",
    "validate_files",
]
