"""Run configs: typed dataclasses with validation that names the bad key, YAML loading, overrides, provenance."""
from lfdeconv.config.run_config import (
    BACKGROUND_AUTO,
    CONFIG_VERSION,
    METHODS,
    DataConfig,
    OutputConfig,
    PsfConfig,
    RawDataConfig,
    ReconstructionConfig,
    RunConfig,
    SceneConfig,
    SimulatedPsfConfig,
    StopConfig,
    SyntheticDataConfig,
    apply_overrides,
    command_line,
    config_from_mapping,
    dump_yaml,
    load_config,
    load_yaml,
    parse_override,
    provenance,
    yaml_error_message,
)
from lfdeconv.config.schema import ConfigError, from_mapping, to_mapping

__all__ = [
    "BACKGROUND_AUTO", "CONFIG_VERSION", "METHODS", "ConfigError", "DataConfig", "OutputConfig", "PsfConfig",
    "RawDataConfig", "ReconstructionConfig", "RunConfig", "SceneConfig", "SimulatedPsfConfig", "StopConfig",
    "SyntheticDataConfig", "apply_overrides", "command_line", "config_from_mapping", "dump_yaml", "from_mapping",
    "load_config", "load_yaml", "parse_override", "provenance", "to_mapping", "yaml_error_message",
]
