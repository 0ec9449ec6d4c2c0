"""How the model represents the action chunk it predicts (model config `action_positions`).

Actions are absolute `[x, y, z, r6, g]` per control step (docs/ARCHITECTURE.md, "Action space"). The model
may predict the TCP position targets either "absolute" (base frame) or "relative" to the TCP position at the
chunk's first frame (base-frame axes): a relative chunk says where the hand goes from here, so the model need
not copy the current position out of the proprioception to every step. Rotation and gripper stay absolute.
Training converts with `actions_to_model` before normalising; `infer` converts back with
`actions_from_model`, so its output is absolute either way. numpy or jax arrays.
"""
import numpy as np

ACTION_POSITIONS = ("absolute", "relative")
TCP_POS = slice(8, 11)  # the TCP position inside proprio = [joints 7, gripper 1, tcp position 3, rot6d 6]
TCP_ROT = slice(11, 17)  # its orientation (rot6d: the first two rotation-matrix columns, as in the actions)


def check_action_positions(mode) -> None:
    if mode not in ACTION_POSITIONS:
        raise ValueError(f"model.action_positions must be one of {ACTION_POSITIONS}, got {mode!r}")


def _xp(x):
    if isinstance(x, np.ndarray):
        return np
    import jax.numpy as jnp

    return jnp


def actions_to_model(actions, proprio, mode: str):
    """Absolute actions [..., Ta, 10] -> the model's representation, given the raw proprio [..., 17] of the
    chunk's first frame."""
    check_action_positions(mode)
    if mode == "absolute":
        return actions
    return _xp(actions).concatenate([actions[..., :3] - proprio[..., None, TCP_POS], actions[..., 3:]], axis=-1)


def actions_from_model(actions, proprio, mode: str):
    """Inverse of `actions_to_model`: the model's representation [..., Ta, 10] -> absolute actions."""
    check_action_positions(mode)
    if mode == "absolute":
        return actions
    return _xp(actions).concatenate([actions[..., :3] + proprio[..., None, TCP_POS], actions[..., 3:]], axis=-1)
