"""Experiment configs: TOML validated by pydantic, one-line errors in the user's dotted path."""

from ffotsmc_cli.config.experiment import *  # noqa: F403
from ffotsmc_cli.config.types import ConfigError, per_joint  # noqa: F401
