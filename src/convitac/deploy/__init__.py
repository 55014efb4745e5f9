"""Using a trained model: :class:`~convitac.deploy.predict.Predictor` (arrays, files, manifests,
videos, live streams), ONNX export (:mod:`~convitac.deploy.onnx`) and what a model costs to run
(:mod:`~convitac.deploy.bench`: parameters, latency, throughput, with and without CEC)."""
