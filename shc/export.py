"""Export a trained policy as ONNX for deployment / sim2sim.

    python -m shc.export --checkpoint DIR --out policy.onnx [--step N] [--no-verify] [--no-robot]

``DIR`` is a policy export (``<workdir>/policy``), an Orbax checkpoint folder or a
training workdir. Writes ``policy.onnx`` (the actor with the observation
normalizer folded in and the GRU state as an explicit input/output) and
``policy.onnx.json`` (inputs, units, frames, history layout, default pose, action
scale, control rate, LiDAR mount and pattern). By default it then checks the ONNX
model against the JAX policy on 20 random steps. See :mod:`shc.deploy.onnx_export`.
"""

from __future__ import annotations

import sys

from shc.deploy.onnx_export import export_onnx, main, verify

__all__ = ["export_onnx", "main", "verify"]

if __name__ == "__main__":
    sys.exit(main())
