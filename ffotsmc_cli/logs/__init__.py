"""One MCAP file per run: message schemas, the writer used in the loop, the reader."""

from ffotsmc_cli.logs.legacy import *  # noqa: F403
from ffotsmc_cli.logs.legacy import JOINT_SIGNALS, LogError, LogWriter, RunLog, read_log  # noqa: F401
