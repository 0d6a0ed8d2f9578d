"""Registered controllers: name -> factory(arm, **static) -> Controller."""
from drsmc_jax.controllers.base import Controller, Obs, make, names, params_from_dict, register
from drsmc_jax.controllers import pid, ladrc, smc, drsmc  # noqa: F401  (register them, in this order)

__all__ = ["Controller", "Obs", "make", "names", "params_from_dict", "register"]
