"""Pure numerics of the BLiSS pipeline (no Prefect here).

Modules, one concept each:
- body model: `template` (the template, skeleton, skinning, joint regressor), `template_build` (anny-7k from
  Anny), `anny_body` (the only module that imports anny), `skinning` (forward kinematics, LBS, inverse LBS);
- data: `scanner` (the virtual 4-tower body scanner), `synth` (synthetic collections), `scan_io` (reading and
  validating scans), `workspace` (the folder contract and ingest), `tables` (Parquet schemas, atomic writes);
- the method: `chamfer` and `metrics`, `shape_space` (PCA), `fit` (the projection g(S)), `poisson` and `njf`
  (the Neural Jacobian Field), `baselines` (non-rigid baselines), `registration` (the per-scan pipeline and the
  run's configuration).

Dimension letters used in docstrings: V vertices, F faces, P scan points, J joints, K components, B batch,
G fitted bone groups.
"""
