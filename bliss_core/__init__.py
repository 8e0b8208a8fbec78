"""Pure numerics of the BLiSS pipeline (no Prefect here).

Modules, one concept each:
- body model: `template` (the template, skeleton, skinning, joint regressor), `template_build` (anny-7k and
  anny-head from Anny), `template_profile` (what differs per built-in template beyond its arrays: the subject,
  g's bones, the scan checks), `anny_body` (the only module that imports anny), `skinning` (forward kinematics,
  LBS, inverse LBS);
- data: `scanner` (the virtual 4-tower body scanner and the head scanner; `scanner_config` their settings), `synth` (synthetic
  collections), `scan_io` (reading and validating scans), `subsample` (the bounded point subset registration uses),
  `plausibility` (one standing person?), `workspace` (the folder contract, the inbox, the stored scans), `ingest`
  (scan files validated into a workspace, scan ids), `locks` (one process per kind of work on a workspace),
  `workspace_check` and `workspace_repair` (`bliss check`: the tables against the files, and their rebuilds),
  `tables` (every Parquet schema, atomic writes);
- the method: `chamfer` and `metrics` (v2v centred / raw / posed, the error along and across the surface, body
  regions), `shape_space` (PCA), `fit` (the projection g(S); `fit_config` its settings, `fit_model` the posed body
  model it fits, `fit_energy` its energy and normal equations, `fit_start` its facing candidates and searched
  start), `final_fit` (pose, betas and smooth offsets fitted to the scan after the deformer), `poisson` (the Poisson
  system), the NJF deformation network f (`njf_config` its settings, `njf_inputs` its per-face features,
  `pose_correction`, `njf_network`, `njf` training and inference, `njf_checkpoint`), `baselines` (non-rigid
  baselines), `peers` (trimesh's non-rigid ICP, for comparison), `diversity` (Table 4);
- one round (paper Algorithm 1): `config` (BlissConfig, the data root), `plan` (the round's sets), `deformers`
  (the Deformer protocol: none, njf, displacement, edge), `models` (a round's model, its version, the model
  cache), `register` (the per-scan path g -> deformer -> final fit -> pose, and the score), `selection` (threshold,
  acceptance, usable pairs), `round_store` (a round's files and their I/O), `round_steps` and `scan_steps` (the
  steps on a workspace), `round_clock` (a round's seconds over its attempts), `round` (`run_round`: Algorithm 1
  in plain Python);
- support: `report` (rendering: PNG figures, markdown, PLY meshes, the machine), `checks` (setting type checks),
  `threads` (compute thread counts), `errors` (the error hierarchy).

Dimension letters used in docstrings: V vertices, F faces, P scan points, J joints, K components, B batch,
G fitted bone groups.
"""
