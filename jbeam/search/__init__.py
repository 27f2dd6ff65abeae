"""Searching the design space: the gradient optimiser with its brute force and local
search, and batched sweeps. Imports only :mod:`jbeam.design` and below.
"""
