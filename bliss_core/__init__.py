"""Pure numerics of the BLiSS pipeline (no Prefect here).

Modules, one concept each: `template` (the body template, its skeleton and skinning), `skinning`
(forward kinematics and LBS), `scanner` (the virtual 4-tower body scanner), `synth` (synthetic scan
collections), `scan_io` (reading and validating scans), `workspace` (the folder contract and ingest),
`tables` (Parquet schemas and atomic writes).

Dimension letters used in docstrings: V vertices, F faces, P scan points, J joints, K components, B batch.
"""
