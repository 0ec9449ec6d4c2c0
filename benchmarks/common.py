"""Shared benchmark helpers: `--variant 'label:key=value;...'` parsing and applying overrides to a config."""
import ast
import importlib.util


def parse_variant(text: str) -> tuple[str, dict]:
    """'label:key=value;key=value' -> (label, {dotted config key: value}); values are Python literals
    (ints, floats, tuples, strings without quotes), e.g. 'condim3:scene_config.pad_condim=3'."""
    label, _, assigns = text.partition(":")
    if not label or not assigns:
        raise ValueError(f"--variant {text!r}: expected 'label:key=value[;key=value...]'")
    out = {}
    for item in assigns.split(";"):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"--variant {text!r}: {item!r} is not key=value")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    return label, out


def apply_overrides(cfg, overrides: dict, open_keys=()):
    """Sets dotted keys of an ml_collections ConfigDict in place; unknown keys raise KeyError, except leaves
    under a node whose dotted path is in `open_keys` (nodes that hold only overrides)."""
    for key, value in overrides.items():
        *path, leaf = key.split(".")
        parent = cfg
        for part in path:
            if part not in parent:
                raise KeyError(f"--variant key {key!r} is not in the config")
            parent = parent[part]
        if leaf not in parent and ".".join(path) not in open_keys:
            raise KeyError(f"--variant key {key!r} is not in the config")
        parent[leaf] = value
    return cfg


def load_config_file(path: str):
    """get_config() of an ml_collections config file (e.g. experiments/configs/train_gpu_short.py)."""
    spec = importlib.util.spec_from_file_location("cfg", path)
    if spec is None:
        raise FileNotFoundError(f"--config {path!r}: not a Python config file")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()
