"""Pipelines: study configuration, stages, executors, tracking, resume and the CLI.

This is the only package that composes the others (``doe``, ``simulators``,
``surrogates``, ``optimizers``, ``reports``).
"""
