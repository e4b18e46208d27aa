"""Stochastic interpolant policies, simulated tasks, scripted experts and the episode store.

A library: it knows nothing of the web app, the database or the `classifiers` package.
"""
