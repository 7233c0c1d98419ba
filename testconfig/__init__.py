"""The typed configuration of a hybrid test: its schema, the TOML file, ``--set`` overrides.

* :mod:`testconfig.spec` - how a key is declared (type, default, unit, range) and checked
* :mod:`testconfig.schema` - every table and key of a test (:class:`TestConfig`)
* :mod:`testconfig.load` - reading TOML and ``--set``, writing TOML, the configuration hash

This package imports nothing of the project; the components take their
parameter records from it, so that each range is written once.
"""
from testconfig.load import (apply_overrides, hil_overrides, as_dict, config_hash, dump_toml, load_config, loads_config,
                             parse_override, replace)
from testconfig.schema import TestConfig
from testconfig.spec import ConfigError

__all__ = ["ConfigError", "hil_overrides", "TestConfig", "load_config", "loads_config", "parse_override", "apply_overrides", "dump_toml",
           "config_hash", "replace", "as_dict"]
