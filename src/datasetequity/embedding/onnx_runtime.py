"""Any torch backend on ONNX Runtime: export once, cache the graph, check it against eager PyTorch.

The graph is exported with PyTorch's TorchScript exporter and cached under
``$DATASETEQUITY_CACHE`` (default ``~/.cache/datasetequity``), keyed by everything that changes it:
the backend's config (model, preprocessing, the checkpoint's content), the digest of the weights
file it is built from, the opset, and the torch (exporter) and onnxruntime versions. A record
beside the graph (``<graph>.json``) holds those inputs and the graph's own BLAKE2b; a graph whose
record is missing or differs, or whose bytes changed, is exported again, with a warning. A fresh export is kept only when ONNX Runtime reproduces eager PyTorch on a
probe batch (cosine >= :data:`MIN_COSINE` per image): a graph that computes something else is
refused with a message, never used.

Exporting needs no ``onnx`` package: the exporter imports it only to insert onnxscript custom
functions, which these networks do not have, so when ``onnx`` is missing that step is skipped.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import threading
from pathlib import Path

from .agreement import cosines, probe_batch

__all__ = ["MIN_COSINE", "OPSET", "GraphCacheError", "cache_folder", "onnx_session", "onnxruntime_available"]

OPSET = 17
# What "the same embeddings" means for a runtime: per image, against eager PyTorch.
MIN_COSINE = 0.9999
_SESSIONS: dict[tuple, object] = {}
_LOCK = threading.Lock()


def onnxruntime_available() -> bool:
    """Whether ``onnxruntime`` can be imported (it is a core dependency; a platform without a
    wheel falls back to eager PyTorch)."""
    import importlib.util

    return importlib.util.find_spec("onnxruntime") is not None


def cache_folder() -> Path:
    return Path(os.environ.get("DATASETEQUITY_CACHE") or Path.home() / ".cache" / "datasetequity")


class GraphCacheError(OSError):
    """The graph cache's folder cannot be written (read-only, a file where the folder should be,
    a full disk): an environment problem, named with the folder and how to choose another."""


def _graph_record(backend) -> dict:
    """Everything the cached graph is a function of: the backend's config (model, preprocessing,
    the checkpoint's content), the BLAKE2b of the weights file the network is built from (a
    package's bundled weights too), the opset and the exporter's and runtime's versions."""
    import onnxruntime
    import torch

    return {"config": backend.config(), "weights_blake2b": backend.weights_digest(),
            "opset": OPSET, "exporter": f"torch {torch.__version__} (TorchScript exporter)", "torch": torch.__version__,
            "onnxruntime": onnxruntime.__version__}


def graph_path(backend, record: dict | None = None) -> Path:
    """Where ``backend``'s exported graph is cached (its record beside it, ``.json``), keyed by
    its :func:`_graph_record` (``record``, when the caller has it already)."""
    record = _graph_record(backend) if record is None else record
    key = hashlib.blake2b(json.dumps(record, sort_keys=True).encode(), digest_size=8).hexdigest()
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in backend.name)
    return cache_folder() / f"{safe}-{backend.preprocess.size}-{key}.onnx"


@contextlib.contextmanager
def _exporter_without_onnx():
    """Let the TorchScript exporter run where the ``onnx`` package is not installed (see the module
    docstring); with ``onnx`` installed, nothing changes."""
    try:
        import onnx  # noqa: F401

        yield
        return
    except ImportError:
        pass
    try:
        from torch.onnx._internal.torchscript_exporter import onnx_proto_utils
    except ImportError:
        raise ImportError("this torch's ONNX exporter needs the onnx package: pip install onnx "
                          "(or use --runtime torch)") from None
    original = onnx_proto_utils._add_onnxscript_fn
    onnx_proto_utils._add_onnxscript_fn = lambda model_bytes, custom_opsets: model_bytes
    try:
        yield
    finally:
        onnx_proto_utils._add_onnxscript_fn = original


def _export(backend, path: Path) -> None:
    import copy
    import warnings

    import torch

    from .._io import atomic_path

    network = copy.deepcopy(backend.network).to("cpu", memory_format=torch.contiguous_format).eval()

    class Features(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, x):
            return backend.forward_with(self.inner, x)

    # eval() on the wrapper too: export restores the wrapper's training flag on every submodule
    # afterwards, and a wrapper left in training mode would switch BatchNorm to batch statistics.
    wrapper = Features(network).eval()
    probe = probe_batch(backend.preprocess.size)
    with torch.inference_mode():
        expected = backend.forward_with(network, torch.from_numpy(probe)).float().numpy()
    with atomic_path(path) as tmp:
        with warnings.catch_warnings(), _exporter_without_onnx():
            warnings.simplefilter("ignore")  # the exporter's deprecation and tracer warnings
            torch.onnx.export(wrapper, (torch.from_numpy(probe),), str(tmp), input_names=["images"], output_names=["features"],
                              dynamic_axes={"images": {0: "batch"}, "features": {0: "batch"}}, opset_version=OPSET, dynamo=False)
        got = _open(tmp, threads=1).run(None, {"images": probe})[0]
        agreement = float(cosines(expected, got).min())
        if not agreement >= MIN_COSINE:
            raise ValueError(f"{backend.name} on ONNX Runtime does not reproduce eager PyTorch (cosine {agreement:.6f} < "
                             f"{MIN_COSINE} on a probe image); use --runtime torch")


def _open(path, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, int(threads))
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # ONNX Runtime's own warnings (unused initialisers) are not the user's business
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _record_path(path: Path) -> Path:
    return path.with_suffix(".json")


def _verified(backend, path: Path, inputs: dict) -> bool:
    """Whether the cached graph at ``path`` is the one exported for ``backend``: its record beside it
    names the same inputs and the graph's bytes have the digest recorded at export. A missing,
    foreign, edited or truncated graph (or record) is not, and is exported again, with a warning."""
    import warnings

    from .._io import file_blake2b

    if not path.exists():
        return False
    why = None
    try:
        record = json.loads(_record_path(path).read_text(encoding="utf-8"))
        if record.get("inputs") != json.loads(json.dumps(inputs)):  # as JSON reads it back (tuples are lists)
            why = "it was exported from other weights, preprocessing or versions"
        elif record.get("graph_blake2b") != file_blake2b(path):
            why = "its bytes are not those exported (changed or truncated)"
    except FileNotFoundError:
        why = f"it has no record {_record_path(path).name} of what it was exported from"
    except (OSError, ValueError, AttributeError) as error:
        why = f"its record {_record_path(path).name} cannot be read ({type(error).__name__}: {error})"
    if why is None:
        return True
    warnings.warn(f"the cached ONNX graph {path} is not {backend.name}'s: {why}; exporting it again", UserWarning, stacklevel=4)
    return False


def _export_into_cache(backend, path: Path, inputs: dict) -> None:
    from .._io import file_blake2b, write_json_atomic

    try:
        _export(backend, path)
        write_json_atomic(_record_path(path), {"inputs": inputs, "graph_blake2b": file_blake2b(path)})
    except (GraphCacheError, ValueError, ImportError):
        raise
    except OSError as error:
        raise GraphCacheError(error.errno, f"cannot write the ONNX graph cache {cache_folder()} ({error.strerror or error}"
                              f"{': ' + str(error.filename) if error.filename else ''}); set DATASETEQUITY_CACHE to a folder "
                              "you may write to, or use --runtime torch") from None


def onnx_session(backend, threads: int):
    """An ONNX Runtime session of ``backend``'s network with ``threads`` intra-op threads, exported
    and checked on first use, and verified against its record on every later first use
    (:func:`_verified`). Sessions are shared within the process (``run`` is thread-safe)."""
    from .._optional import require

    require("onnxruntime", "onnx")  # a core dependency; missing only where a platform has no wheel
    inputs = _graph_record(backend)
    path = graph_path(backend, inputs)
    with _LOCK:
        key = (str(path), int(threads))
        if key not in _SESSIONS:
            if not _verified(backend, path, inputs):
                _export_into_cache(backend, path, inputs)
            _SESSIONS[key] = _open(path, threads)
        return _SESSIONS[key]
