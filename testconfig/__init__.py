"""The typed configuration of a hybrid test (TOML file, ``--set`` overrides, validation)."""
