"""Registers lcbench's run schema (lcbench.config.Config) in Hydra's ConfigStore."""

from hydra.core.config_store import ConfigStore

from lcbench.config import Config

ConfigStore.instance().store(name="lcbench_schema", node=Config)
