"""List defaults written in the package's code for names the TOML configs also set.

    python tools/find_defaults.py        (exit 1 when any are found)

A keyword default or a NamedTuple/dataclass field default in drsmc_jax/ whose name is a
key of configs/default.toml (at any depth), and every `.get(key, default)` on a config
table, is a second source of that default; the TOML should be the only one."""
from __future__ import annotations

import ast
import pathlib
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]

# reviewed: the same name as a TOML key, but not that setting's default
ALLOWED = {
    "drsmc_jax/actuator_data.py: split_runs(seed=0)": "the network's data split seed, not tune.seed",
    "drsmc_jax/actuator_data.py: train(seed=0)": "the network's initialisation seed, not tune.seed",
    "drsmc_jax/config.py: cfg.get('scenario', {})": "a table that may be absent: none",
    "drsmc_jax/config.py: cfg.get('gains', {})": "a table that may be absent: none",
    "drsmc_jax/config_check.py: cfg['tune'].get('bounds', {})": "a table that may be absent: none",
    "drsmc_jax/controllers/base.py: Obs.ref_ff = 0.0": "0 = off, for an observation built without a scenario",
    "drsmc_jax/loop.py: make_rollout(unroll=1)": "1 = a plain loop (tune.unroll sets the tuning rollouts')",
    "drsmc_jax/plant.py: Arm.backend = 'mjx'": "what load_arm builds; tune.backend resolves it (config.arm_from_config)",
    "drsmc_jax/twin.py: TwinConfig.delay_steps = 3": "the twin's (the robot's) actuation delay, not sensor.delay_steps",
}


def toml_keys(d, out=None):
    out = set() if out is None else out
    for k, v in d.items():
        out.add(k)
        if isinstance(v, dict):
            toml_keys(v, out)
    return out


def literal(node):
    try:
        return ast.literal_eval(node)
    except ValueError:
        return ast.unparse(node)


def scan(path: pathlib.Path, keys: set) -> list[str]:
    tree = ast.parse(path.read_text())
    rel = path.relative_to(ROOT)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            for arg, d in pairs:
                if arg.arg in keys and literal(d) is not None:
                    found.append(f"{rel}:{d.lineno}: {node.name}({arg.arg}={ast.unparse(d)})")
        elif isinstance(node, ast.ClassDef):
            for st in node.body:
                if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name) and st.value is not None \
                        and st.target.id in keys:
                    found.append(f"{rel}:{st.lineno}: {node.name}.{st.target.id} = {ast.unparse(st.value)}")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get" \
                and len(node.args) == 2 and isinstance(node.args[0], ast.Constant) and node.args[0].value in keys:
            found.append(f"{rel}:{node.lineno}: {ast.unparse(node)}")
    return found


def main() -> int:
    keys = toml_keys(tomllib.loads((ROOT / "configs" / "default.toml").read_text()))
    keys -= {"lo", "hi", "log"}  # the bounds' own structure
    found = [f for p in sorted((ROOT / "drsmc_jax").rglob("*.py")) for f in scan(p, keys)]
    key = lambda f: f.split(":", 1)[0] + ":" + f.split(":", 2)[2]  # noqa: E731  (without the line number)
    left = [f for f in found if key(f) not in ALLOWED]
    print("\n".join(left) if left else f"no defaults in code for names the TOML sets ({len(found)} reviewed "
          f"same-name uses allowed, see ALLOWED)")
    return 1 if left else 0


if __name__ == "__main__":
    sys.exit(main())
