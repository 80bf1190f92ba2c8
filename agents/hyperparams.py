"""Hyperparameter files in the RL Baselines3 Zoo format (rl_zoo3's ``hyperparams/ALGO.yml``):
one entry per environment id, read by ``micropump train --hyperparams FILE`` and by
``python -m rl_zoo3.train -conf FILE``.

    PeristalticPump-v1:
      n_envs: 16
      n_timesteps: !!float 2e5
      policy: 'MlpPolicy'
      normalize: true            # or "{'norm_obs': True, 'norm_reward': False}"
      n_steps: 64
      learning_rate: lin_3e-4    # rl_zoo3's linear schedule
      policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.Tanh)"

The project's files are ``agents/hyperparams/ppo.yml`` and ``sac.yml`` (``default_file``).
Strings that rl_zoo3 evaluates as Python (``policy_kwargs``, ``normalize``) are parsed here
without ``eval``: a ``dict(...)`` call or dict literal of literals, with ``nn.<Activation>``
for torch activations.
"""

from __future__ import annotations

import ast
import os

__all__ = ["ACTIVATIONS", "UNSUPPORTED", "ZOO_KEYS", "default_file", "describe", "family_entry",
           "linear_schedule", "load_hyperparams", "parse_python_value"]

# keys of a zoo entry that are not algorithm arguments
ZOO_KEYS = ("n_envs", "n_timesteps", "policy", "normalize", "policy_kwargs", "env_kwargs")
# zoo keys this project does not implement (refused with a message, not ignored)
UNSUPPORTED = ("env_wrapper", "frame_stack", "callback", "vec_env_wrapper", "normalize_kwargs")
ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid")


def default_file(algo: str) -> str:
    """The project's hyperparameter file of ``algo`` (ppo or sac)."""
    return os.path.join(os.path.dirname(__file__), "hyperparams", f"{algo}.yml")


def _literal(node: ast.AST, where: str):
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
        if node.args:
            raise ValueError(f"{where}: dict(...) takes keyword arguments only")
        return {k.arg: _literal(k.value, where) for k in node.keywords}
    if isinstance(node, ast.Dict):
        return {_literal(k, where): _literal(v, where) for k, v in zip(node.keys, node.values)}
    if isinstance(node, ast.List | ast.Tuple):
        vals = [_literal(v, where) for v in node.elts]
        return vals if isinstance(node, ast.List) else tuple(vals)
    if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
            and node.value.id == "nn"):
        if node.attr not in ACTIVATIONS:
            raise ValueError(f"{where}: nn.{node.attr}: not one of the activations "
                             f"{', '.join('nn.' + a for a in ACTIVATIONS)}")
        import torch.nn as nn

        return getattr(nn, node.attr)
    if isinstance(node, ast.Constant) or (isinstance(node, ast.UnaryOp)
                                          and isinstance(node.op, ast.USub)):
        return ast.literal_eval(node)
    raise ValueError(f"{where}: {ast.unparse(node)!r} is not a literal, dict(...) or nn.<name>")


def parse_python_value(text, where: str):
    """A zoo string value (``"dict(net_arch=[64, 64])"``) as Python, without ``eval``;
    non-strings pass unchanged."""
    if not isinstance(text, str):
        return text
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"{where}: {text!r} does not parse ({exc.msg})") from None
    return _literal(tree.body, where)


def linear_schedule(initial: float):
    """rl_zoo3's ``lin_X``: the rate falls linearly from X to 0 over training."""
    def rate(progress_remaining: float) -> float:
        return progress_remaining * initial
    rate.initial = initial  # for the record in meta.json
    return rate


def _schedule(value, where: str):
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            return linear_schedule(float(value[4:]))
        except ValueError:
            raise ValueError(f"{where}: {value!r}: lin_ needs a number (e.g. lin_3e-4)") \
                from None
    return value


def family_entry(env_id: str, entries: list) -> str | None:
    """The id among ``entries`` registered with the environment class of ``env_id``, or
    None."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the ids)

    try:
        entry = gym.spec(env_id).entry_point
    except gym.error.Error:
        return None
    for other in entries:
        try:
            if isinstance(other, str) and gym.spec(other).entry_point == entry:
                return other
        except gym.error.Error:
            continue
    return None


def load_hyperparams(path: str, env_id: str) -> dict:
    """The entry of ``env_id`` in the zoo file ``path``, split into
    ``{"n_envs", "n_timesteps", "policy", "normalize" (dict of VecNormalize arguments or
    None), "policy_kwargs", "env_kwargs", "algo_kwargs"}`` (absent keys: None / {}). A
    variant id without an entry of its own (``PeristalticPumpCaseV-v0``, ...) takes the entry
    of the first id in the file whose environment class it shares (``PeristalticPump-v1``)."""
    import yaml

    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        raise ValueError(f"hyperparams={path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"hyperparams={path}: not YAML ({str(exc).splitlines()[0]})") \
            from None
    if isinstance(data, dict) and env_id not in data:
        env_id = family_entry(env_id, list(data)) or env_id
    if not isinstance(data, dict) or env_id not in data:
        have = ", ".join(map(str, data)) if isinstance(data, dict) else "none"
        raise ValueError(f"hyperparams={path}: no entry for {env_id} (entries: {have})")
    entry = data[env_id]
    if not isinstance(entry, dict):
        raise ValueError(f"hyperparams={path}: the {env_id} entry must be a mapping")
    bad = [k for k in entry if k in UNSUPPORTED]
    if bad:
        raise ValueError(f"hyperparams={path}: {', '.join(bad)}: not supported by "
                         "micropump train (rl_zoo3 reads them)")
    where = f"hyperparams={path} [{env_id}]"
    norm = parse_python_value(entry.get("normalize", False), f"{where} normalize")
    if norm is True:
        norm = {}
    elif norm is False or norm is None:
        norm = None
    elif not isinstance(norm, dict):
        raise ValueError(f"{where} normalize: must be true, false or a dict of VecNormalize "
                         "arguments")
    out = {"n_envs": entry.get("n_envs"), "n_timesteps": entry.get("n_timesteps"),
           "policy": entry.get("policy", "MlpPolicy"), "normalize": norm,
           "policy_kwargs": parse_python_value(entry.get("policy_kwargs", {}),
                                               f"{where} policy_kwargs") or {},
           "env_kwargs": parse_python_value(entry.get("env_kwargs", {}),
                                            f"{where} env_kwargs") or {}}
    algo_kwargs = {}
    for k, v in entry.items():
        if k in ZOO_KEYS:
            continue
        algo_kwargs[k] = _schedule(v, f"{where} {k}") if k in ("learning_rate",
                                                                 "clip_range") else v
    out["algo_kwargs"] = algo_kwargs
    for k in ("n_envs", "n_timesteps"):
        v = out[k]
        if v is not None and (isinstance(v, bool) or not float(v).is_integer() or v < 1):
            raise ValueError(f"{where} {k}: {v!r} must be a positive integer")
        out[k] = None if v is None else int(v)
    if not isinstance(out["policy_kwargs"], dict) or not isinstance(out["env_kwargs"], dict):
        raise ValueError(f"{where}: policy_kwargs and env_kwargs must be dicts")
    return out


def describe(hp: dict) -> dict:
    """``hp`` as JSON-ready values (schedules as 'lin_X', activations by name)."""
    def plain(v):
        if callable(v) and hasattr(v, "initial"):
            return f"lin_{v.initial:g}"
        if isinstance(v, type):
            return f"nn.{v.__name__}"
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        return v
    return plain(hp)
