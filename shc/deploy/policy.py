"""Run an exported ONNX policy with onnxruntime (no JAX): input checks, GRU state carried.

    pol = OnnxPolicy("policy.onnx")
    pol.reset()                                  # at every episode start
    action = pol({"proprio": p, "lidar": pts, "lidar_mask": mask})   # unbatched numpy
"""

from __future__ import annotations

import json
import os
from typing import Mapping

import numpy as np

from shc.deploy import meta_path


class PolicyInputError(ValueError):
    """An observation does not match what the exported model expects."""


def load_meta(onnx_path: str, session=None) -> dict:
    """The JSON description an exported model carries in its ``metadata_props``.

    The copy beside the model (``<model>.onnx.json``, for people and other tools) must
    agree with it: a stale or half-rewritten pair raises instead of running the model
    with another export's action scale or layout.
    """
    if session is None:
        import onnxruntime as ort
        session = ort.InferenceSession(os.fspath(onnx_path), providers=["CPUExecutionProvider"])
    props = session.get_modelmeta().custom_metadata_map
    if "shc" not in props:
        raise PolicyInputError(f"{onnx_path} carries no 'shc' metadata (not written by "
                               "shc.export); re-export it with python -m shc.export")
    meta = json.loads(props["shc"])
    jp = meta_path(onnx_path)
    if os.path.exists(jp):
        with open(jp) as f:
            try:
                beside = json.load(f)
            except json.JSONDecodeError as e:
                raise PolicyInputError(f"{jp} is not valid JSON ({e}); re-export the policy "
                                       "with python -m shc.export") from e
        if beside != meta:
            raise PolicyInputError(
                f"{jp} does not match the metadata embedded in {onnx_path} (a stale or "
                "half-written export); re-export with python -m shc.export, or delete the "
                ".json to use the model's own")
    return meta


class OnnxPolicy:
    """A stateful single-robot policy around an ``onnxruntime.InferenceSession``."""

    def __init__(self, onnx_path: str, threads: int | None = 1):
        onnx_path = os.fspath(onnx_path)
        if not os.path.isfile(onnx_path):
            raise FileNotFoundError(f"policy model {onnx_path!r} does not exist (export one "
                                    "with python -m shc.export --checkpoint DIR --out "
                                    f"{onnx_path})")
        try:
            import onnxruntime as ort
        except ModuleNotFoundError as e:
            raise ModuleNotFoundError("running an exported policy needs 'onnxruntime' "
                                      "(pip install onnxruntime, or pip install "
                                      "'shc[deploy]')") from e
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = int(threads)
            so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
        self.meta = load_meta(onnx_path, self.session)
        self.path = onnx_path
        ins = {i.name: i for i in self.session.get_inputs()}
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        # Per-observation shapes without the batch dim (fixed in the export).
        self.observation_shapes = {n: tuple(int(d) for d in ins[n].shape[1:])
                                   for n in self.input_names if n != "gru_state"}
        self.has_state = "gru_state" in ins
        self.state_size = int(ins["gru_state"].shape[1]) if self.has_state else 0
        self.action_size = int(self.meta.get("action_size",
                                             self.session.get_outputs()[0].shape[1]))
        self.reset()

    def reset(self, batch: int = 1) -> None:
        """Zero GRU state (call at every episode start)."""
        self.state = np.zeros((batch, self.state_size), np.float32)

    def _check(self, obs: Mapping, batched: bool) -> dict:
        missing = [n for n in self.observation_shapes if n not in obs]
        if missing:
            raise PolicyInputError(f"observation lacks {missing}; the exported policy takes "
                                   f"{list(self.observation_shapes)}")
        feed = {}
        for n, shape in self.observation_shapes.items():
            x = np.asarray(obs[n])
            got = x.shape[1:] if batched else x.shape
            if tuple(got) != shape:
                raise PolicyInputError(
                    f"observation {n!r} has shape {tuple(got)}{' (after the batch dim)' if batched else ''}; "
                    f"the exported policy {os.path.basename(self.path)} expects {shape}"
                    + (f" (proprio = {shape[0]} history frames x {shape[1]} features)"
                       if n == "proprio" else ""))
            dtype = np.bool_ if n == "lidar_mask" else np.float32
            if n == "lidar_mask" and x.dtype != np.bool_:
                x = x != 0  # as the JAX policy reads it (any nonzero value is valid)
            if not np.all(np.isfinite(x)) and n != "lidar_mask":
                raise PolicyInputError(f"observation {n!r} has non-finite values")
            feed[n] = np.ascontiguousarray(x if batched else x[None], dtype=dtype)
        return feed

    def __call__(self, obs: Mapping, batched: bool = False) -> np.ndarray:
        """Action for one observation dict (unbatched unless ``batched``); carries the state."""
        feed = self._check(obs, batched)
        b = next(iter(feed.values())).shape[0]
        if self.has_state:
            if self.state.shape[0] != b:
                raise PolicyInputError(f"batch {b} but the carried GRU state has batch "
                                       f"{self.state.shape[0]}; call reset(batch={b})")
            feed["gru_state"] = self.state
        out = self.session.run(None, feed)
        res = dict(zip(self.output_names, out))
        if self.has_state:
            self.state = res["gru_state_out"]
        action = res["action"]
        return action if batched else action[0]
