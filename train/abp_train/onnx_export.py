"""The one dynamo ONNX export every package writer uses (our policies, and the importers of policies
trained elsewhere): a symbolic batch dimension on the inputs, weights inside the file.

It imports torch only when called, so the importers' venv (LeRobot's, another torch) can use it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

#: Largest batch the exported graphs are declared for (the batch dimension is symbolic below it).
MAX_EXPORT_BATCH = 4096
#: Batch of the example inputs used for tracing (not 0 or 1, which torch.export would specialize).
EXAMPLE_BATCH = 2


def batch_dim():
    """The symbolic batch dimension, 1 ..= :data:`MAX_EXPORT_BATCH`."""
    import torch

    return torch.export.Dim("batch", min=1, max=MAX_EXPORT_BATCH)


def export_onnx(module, args: tuple, path: Path, input_names: list[str], output_names: list[str],
                dynamic_shapes: tuple | None = None) -> None:
    """Exports ``module`` called on ``args`` to ``path``; ``dynamic_shapes`` defaults to the batch
    dimension (axis 0) of every argument, one entry each."""
    import torch

    if dynamic_shapes is None:
        batch = batch_dim()
        dynamic_shapes = tuple({0: batch} for _ in args)
    with warnings.catch_warnings():
        # All inputs share one batch Dim on purpose; the exporter warns that it keeps one name for them.
        warnings.filterwarnings("ignore", message=".*will not be used, since it shares the same shape constraints")
        program = torch.onnx.export(
            module,
            args,
            input_names=input_names,
            output_names=output_names,
            dynamic_shapes=dynamic_shapes,
            dynamo=True,
            external_data=False,
            optimize=True,
            verbose=False,
        )
    program.save(str(path), external_data=False)
