"""Registered controllers: name -> factory(arm, **static) -> Controller."""
from drsmc_jax.controllers.base import Controller, Obs, make, names, params_from_dict, register
from drsmc_jax.controllers import pid, ladrc, smc  # noqa: F401  (register pid, ladrc, smc, drsmc)

__all__ = ["Controller", "Obs", "make", "names", "params_from_dict", "register"]
