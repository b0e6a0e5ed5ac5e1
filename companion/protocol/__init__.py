"""The bottom layer: MAVLink's numbers and the small pure helpers every layer above shares.

:mod:`companion.protocol.enums` (modes, frames, commands, results, message ids) and
:mod:`companion.protocol.geodesy` (the local NED frame about GPS_GLOBAL_ORIGIN). The standard library
only: nothing of the companion's, no pymavlink (tests/test_imports.py holds it to that), so the numeric
core and the link layer name the same numbers from the same place.
"""
