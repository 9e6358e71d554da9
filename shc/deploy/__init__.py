"""Deployment of trained shc policies: ONNX export and a C-MuJoCo sim2sim runner.

* :mod:`shc.deploy.onnx_export` -- the actor (observation normalization, PointNet
  encoder, GRU with its hidden state as an explicit input/output, MLP) written as a
  plain ONNX graph from the Flax parameters, plus a JSON describing every input
  (CLI: ``python -m shc.export --checkpoint DIR --out policy.onnx``).
* :mod:`shc.deploy.policy` -- :class:`OnnxPolicy`, the onnxruntime wrapper with input
  checks and the GRU state carried between calls (no JAX needed).
* :mod:`shc.deploy.lidar_np` -- the Mid-360 rolling-window pattern and the sensor
  noise model in NumPy, ray cast with ``mujoco.mj_multiRay``.
* :mod:`shc.deploy.mujoco_runner` -- the 50 Hz sim2sim loop on C MuJoCo with the
  full Menagerie model (meshes, all contacts, robot-obstacle contacts on)
  (CLI: ``python -m shc.deploy.mujoco_runner --policy policy.onnx --scenario suspended``).

The runner, the policy wrapper and the NumPy LiDAR need ``onnxruntime`` and
``mujoco`` only at run time; the export needs ``onnx`` (``pip install shc[deploy]``).
"""

META_SUFFIX = ".json"


def meta_path(onnx_path: str) -> str:
    """The JSON description written beside an exported model: ``<model>.onnx.json``."""
    return str(onnx_path) + META_SUFFIX
