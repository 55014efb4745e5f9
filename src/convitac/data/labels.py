"""The label conventions every data source shares, importable without torch (``predict
--runtime onnxruntime`` reads manifests with them): the unknown label and the binary tasks'
classes. :mod:`convitac.data.sample` re-exports both."""

from __future__ import annotations

UNKNOWN = -1
# The binary tasks' classes, in label order.
BINARY_NAMES = {
    "hardness": ["soft", "hard"],
    "roughness": ["smooth", "rough"],
    "grasp": ["failure", "success"],
}
