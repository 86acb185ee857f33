"""Moved to :mod:`gush3r.foundation.official`; kept for one release."""

from gush3r.foundation.official import (  # noqa: F401
    SAFETENSORS_FORMAT,
    CheckpointError,
    check_state_dict,
    config_for,
    convert_official,
    load_state_dict_strict,
    map_names,
    materialize,
    parse_model_string,
    read_checkpoint,
    read_official,
    read_safetensors,
    save_safetensors,
)
