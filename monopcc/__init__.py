"""MonoPCC: self-supervised monocular depth and camera motion for endoscopy, in PyTorch, without ROS.

Rooms, lowest first (docs/ARCHITECTURE.md): the base (`geometry`, `messages`, `safe_load`); `data` and
`networks`; `method` (the paper's equations) and `inference` (model files, engine, stream arithmetic);
`evaluation`; `training`. Each imports only rooms below it.
"""
