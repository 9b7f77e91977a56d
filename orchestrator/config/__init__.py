"""The experiment configuration: `experiments.yaml` validated into typed, frozen objects.

Why a hand-written validator: every mistake must name the YAML line and the key path (`train[3].root`, line 42),
and unknown keys must be rejected (a typo such as `iter:` would otherwise silently train with the default).
The YAML is read with `yaml.safe_load` semantics; the composed node tree supplies the line numbers. (pydantic v2
was weighed: its errors would need translating back, type by type, into these located messages, and checks that
span sections stay hand-written either way, so it would add a layer rather than remove one.)

The rooms: `model` (what an experiment is: the frozen dataclasses), `reading` (file → YAML with lines, duplicate
keys, `--set` overrides, command-line replacements), `parse` (the top level) with one module per section
(`datasets`, `schedule`, `models`, `executor`, `store_url`). Each section declares its keys in a table (`keys`:
names, required, meaning, JSON type) that both its validator and `schema` (the JSON Schema for editors) read.
`reader` is typed access that fails at a key path; `errors` holds ConfigError, key paths and their lines.
Import from here: `from orchestrator.config import ...`.
"""
from orchestrator.config.datasets import OPTION_KEYS
from orchestrator.config.errors import ConfigError, key_path
from orchestrator.config.model import (BENCHMARKS, CLIP_MODES, DEFAULT_CLIP, FINGERPRINT_MODES, HEADLINE_METRIC,
                                       METRICS, TRAINER_CLIP, DatasetConfig, EvaluationConfig, ExecutorConfig,
                                       ExperimentConfig, ModelConfig, PretrainConfig, ScheduleConfig,
                                       TrackingConfig)
from orchestrator.config.parse import parse_config
from orchestrator.config.reading import (DEFAULT_CONFIG, DEMO_CONFIG, apply_override, config_path_from_args,
                                         load_config, load_config_from_args)
from orchestrator.config.schedule import RESERVED_ARGS, SCHEDULE_OWN_KEYS
from orchestrator.config.schema import SCHEMA_FILE, experiment_schema, schema_text
from orchestrator.config.store_url import STORE_URL_ENV

__all__ = ["BENCHMARKS", "CLIP_MODES", "DEFAULT_CLIP", "DEFAULT_CONFIG", "DEMO_CONFIG", "FINGERPRINT_MODES",
           "HEADLINE_METRIC", "METRICS", "OPTION_KEYS", "RESERVED_ARGS", "SCHEDULE_OWN_KEYS", "SCHEMA_FILE",
           "STORE_URL_ENV", "TRAINER_CLIP", "ConfigError", "DatasetConfig", "EvaluationConfig", "ExecutorConfig",
           "ExperimentConfig", "ModelConfig", "PretrainConfig", "ScheduleConfig", "TrackingConfig", "apply_override",
           "config_path_from_args", "experiment_schema", "key_path", "load_config", "load_config_from_args",
           "parse_config", "schema_text"]
