"""The beam as a mechanical model: laminate -> element -> assembly -> modal -> state space.

Imports only :mod:`jbeam.config`, :mod:`jbeam.errors` and :mod:`jbeam.pytree`.
"""
