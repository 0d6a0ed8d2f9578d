"""The full design process of Sec. 3.1 for one controller (or all four):
ESO under J, then the law under J_e with that ESO, then a joint fine-tune of
ESO and law together under J_e (separation principle, then the complete
closed-loop response).

    python -m train.pipeline --controller drsmc [--config configs/paper.toml]
    python -m train.pipeline --controller all      # four controllers, same budget, then --compare
"""
from __future__ import annotations

import copy
import dataclasses
import pathlib

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import controllers, tuning
from train import simulate, tuning_cli

HAS_ESO = ("ladrc", "drsmc")


def choose_eso(evaluate, start, tuned, fields):
    """The separation principle, checked: J tunes the ESO on replayed data, but an
    observer that estimates well can still serve the closed loop badly. Score under
    J_e (`evaluate`: params with (P, nj) leaves -> (P, nj)) the start gains, the
    J-tuned ESO, and their per-joint mix (the tuned ESO only where it does not raise
    that joint's J_e); return (params, label) with the lowest sum of log J_e."""
    stack = lambda *ps: jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), *ps)
    J2 = np.asarray(evaluate(stack(start, tuned)))
    keep = J2[1] <= J2[0]  # joints where the tuned ESO helps (or ties)
    mix = start._replace(**{f: jnp.where(keep, jnp.asarray(getattr(tuned, f)), jnp.asarray(getattr(start, f)))
                            for f in fields})
    J = np.concatenate([J2, np.asarray(evaluate(stack(mix)))], 0)
    i = int(np.argmin(tuning.log_score(J)))
    mixed = (f"J-tuned ESO on joints {np.flatnonzero(keep).tolist()}, start ESO elsewhere" if keep.any()
             else "start ESO (the tuned one helps no joint)")
    label = ("start ESO", "J-tuned ESO", mixed)[i]
    return (start, tuned, mix)[i], label, J


def run_one(args, cfg, arm, settings, controller: str) -> dict:
    print(f"=== {controller} ===")
    base = tuning_cli.load_base(None, cfg, arm, controller)
    if controller in HAS_ESO:
        st = tuning.eso_stage(arm, cfg, controller, settings, base, sharding=tuning_cli.SHARDING)
        tuned = tuning_cli.run_stage(args, cfg, arm, settings, st, controller, f"{controller}_eso", "J", base)["params"]
        law = tuning.law_stage(arm, cfg, controller, settings, tuned, sharding=tuning_cli.SHARDING)
        base, label, J = choose_eso(law.evaluate, base, tuned, st.space.names)
        print(f"closed-loop check of the ESO under J_e (mean over joints): start {np.mean(J[0]):.5g}, "
              f"J-tuned {np.mean(J[1]):.5g}, mix {np.mean(J[2]):.5g}: the law stage uses the {label}")
    st = tuning.law_stage(arm, cfg, controller, settings, base, sharding=tuning_cli.SHARDING)
    r = tuning_cli.run_stage(args, cfg, arm, settings, st, controller, f"{controller}_law", "J_e", base)
    base = r["params"]
    # joint fine-tune over the ESO and law parameters together, seeded with the result so far
    fcfg = copy.deepcopy(cfg)
    bounds = fcfg["tune"]["bounds"]
    joint = dict(bounds.get(f"eso_{controller}", {}))
    joint.update(bounds[controller])
    bounds[f"joint_{controller}"] = joint
    fine = dataclasses.replace(settings, ga=settings.ga._replace(generations=max(2, settings.ga.generations // 3)))
    st = tuning.law_stage(arm, fcfg, controller, fine, base, table=f"joint_{controller}", sharding=tuning_cli.SHARDING)
    return tuning_cli.run_stage(args, fcfg, arm, fine, st, controller, controller, "J_e", base)


def main(argv=None):
    p = tuning_cli.parser(__doc__, controllers.names() + ("all",))
    args = p.parse_args(argv)
    cfg, arm, settings = tuning_cli.setup(args)
    names = controllers.names() if args.controller == "all" else (args.controller,)
    results = {n: run_one(args, cfg, arm, settings, n) for n in names}
    if args.controller == "all":
        out = pathlib.Path(args.out)
        base = ["--gains-dir", str(out), "--out", str(out)] + sum([["--set", s] for s in args.set], [])
        if args.config:
            base += ["--config", args.config]
        for scen in ("square", "disturbance"):
            simulate.main(["--compare", "--scenario", scen] + base)
    return results


if __name__ == "__main__":
    main()
