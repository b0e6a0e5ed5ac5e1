"""Numeric core: vehicle model, DT models, QP/SQP, estimation, references.

Imports numpy and scipy only: no pymavlink, python-can, torch, and no I/O.
"""
