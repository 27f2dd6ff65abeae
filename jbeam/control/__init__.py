"""Sampled-data control of a state-space model: ZOH discretisation at tau and tau/N,
the output-injection gain G, the multirate gain K (LMI), the POF design pipeline,
multirate simulation and the tap's arrival-time statistics.

Imports only :mod:`jbeam.model` and the base modules.
"""
