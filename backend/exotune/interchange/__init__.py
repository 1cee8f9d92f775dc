"""File formats exotune exchanges with other tools, beyond the core's trial CSV.

Outside ``exotune.core`` because they need libraries the core must not import
(pyarrow); they build and return core objects, validated by the core's rules.
"""
