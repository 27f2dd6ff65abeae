"""The design problem: the phase-averaged cost, its parametrisation, the deployed gain,
independent references (LQR floor) and certification of the loop as built.

Imports only :mod:`jbeam.control`, :mod:`jbeam.model` and the base modules.
"""
