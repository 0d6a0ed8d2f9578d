"""Learning-based tuning (Sec. 3.1): the ESO stage under J (Eq. 25), the law stage
under J_e (Eqs. 26-27), the population search (the paper's GA or CMA-ES) with
checkpoint and resume, gradient refinement, and the closed-loop guard.

    from drsmc_jax import tune
    settings = tune.settings_from_config(cfg)
    stage = tune.law_stage(arm, cfg, "drsmc", settings, start)
    result = tune.tune(stage, settings, start=start, nj=arm.nj)
    result.params                      # no worse than `start` under the guard's rule
    tune.pipeline(arm, cfg, "drsmc", settings)   # ESO, law, joint fine-tune
"""
from drsmc_jax.tune.api import (HAS_ESO, NOT_RESULT, TuneResult, checkpoint_path, closed_loop_evaluate,  # noqa: F401
                                compile_ahead, compiles_ahead,
                                joint_bounds, named_checks, pipeline, run_provenance, tune, tune_stage)
from drsmc_jax.tune.merge import merging  # noqa: F401
from drsmc_jax.tune.gradient import log_loss_grad, refine  # noqa: F401
from drsmc_jax.tune.search import INIT_KEY, GAResult, flatten, population_sharding, run_search  # noqa: F401
from drsmc_jax.tune.selection import GuardResult, guard, log_score, select  # noqa: F401
from drsmc_jax.tune.settings import TrainDist, TuneSettings, sample_scenarios, settings_from_config  # noqa: F401
from drsmc_jax.tune.space import assemble, boundary_layer_gain, encode, space_for, stage_params  # noqa: F401
from drsmc_jax.tune.stages import Stage, chunked, distribute, eso_stage, law_stage, shared_scorers  # noqa: F401
