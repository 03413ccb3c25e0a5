"""abp_train: datasets -> BiAP B-spline targets -> flow-matching DiT -> ONNX model package.

Modules, in data-flow order:

- :mod:`abp_train.spline` -- clamped uniform B-spline basis and batched least-squares fit (= abp-spline, scipy);
- :mod:`abp_train.data` -- episode readers: ACT/ABPolicy HDF5, LeRobot v2/v3 parquet, simulator recordings, npy;
- :mod:`abp_train.targets` -- BiAP windows [t-P, t+H) with edge padding, state histories, min-max stats;
- :mod:`abp_train.model` -- observation encoder (state MLP, extras, frozen DINOv2-style ViT) and the DiT;
- :mod:`abp_train.flow` -- flow-matching loss and the server's Euler sampler;
- :mod:`abp_train.train` -- the training CLI (AdamW, cosine schedule, checkpoints, validation);
- :mod:`abp_train.package` -- policy.json and the ONNX names of the model-package contract (numpy only);
- :mod:`abp_train.export` -- dynamo ONNX export with dynamic batch and the ONNX Runtime parity check;
- :mod:`abp_train.layout` -- the hoisted and unrolled package layouts and reduced precision (onnx only);
- :mod:`abp_train.bench_model` -- the DiT-sized random-weight package for the server benchmarks.

Only ``spline``, ``targets``, ``package``, ``layout`` and ``data`` import without PyTorch.
"""
