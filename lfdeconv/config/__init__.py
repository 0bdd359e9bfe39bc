"""Run configs: typed dataclasses with validation that names the bad key, YAML loading, overrides, provenance.

The sections are the dataclasses of :mod:`lfdeconv.config.sections`; loading, ``--set`` overrides,
renamed keys and provenance are in :mod:`lfdeconv.config.run_config`; the type checks that name the
key are in :mod:`lfdeconv.config.schema`. The built-in demo run is the packaged ``demo.yaml``.
"""
from lfdeconv.config.run_config import (
    DEMO_CONFIG_FILE,
    RENAMED_KEYS,
    RenamedKeyWarning,
    apply_overrides,
    command_line,
    config_from_mapping,
    demo_mapping,
    dump_yaml,
    load_config,
    load_yaml,
    parse_override,
    provenance,
    rename_keys,
    yaml_error_message,
)
from lfdeconv.config.schema import ConfigError, from_mapping, to_mapping
from lfdeconv.config.sections import (
    BACKGROUND_AUTO,
    CONFIG_VERSION,
    METHODS,
    DataConfig,
    OutputConfig,
    PenaltyConfig,
    PSFConfig,
    PsfConfig,
    RawDataConfig,
    ReconstructionConfig,
    RunConfig,
    SceneConfig,
    SimulatedPSFConfig,
    SimulatedPsfConfig,
    StopConfig,
    SyntheticDataConfig,
)

__all__ = [
    "BACKGROUND_AUTO", "CONFIG_VERSION", "DEMO_CONFIG_FILE", "METHODS", "RENAMED_KEYS", "ConfigError", "DataConfig",
    "OutputConfig", "PenaltyConfig", "PSFConfig", "PsfConfig", "RawDataConfig", "ReconstructionConfig", "RenamedKeyWarning", "RunConfig",
    "SceneConfig", "SimulatedPSFConfig", "SimulatedPsfConfig", "StopConfig", "SyntheticDataConfig",
    "apply_overrides", "command_line", "config_from_mapping", "demo_mapping", "dump_yaml", "from_mapping",
    "load_config", "load_yaml", "parse_override", "provenance", "rename_keys", "to_mapping", "yaml_error_message",
]
