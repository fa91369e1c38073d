"""The scenario generator: the project's embedded default dataset.

Built-in maps (`maps_builtin`), how their routes relate (`network`), driver
models (`drivers`), demand (`scenario`), the simulation (`simulate`), invariants
of its output (`checks`) and the files and presets the command line writes
(`dataset`).
"""
