"""rice-client: the light Python client of the RICE refinement service (REST and gRPC).

numpy arrays (or image files) in, numpy arrays out; no torch, no server code.

```python
from rice_client import GrpcClient, RestClient, Overloaded

with RestClient("http://127.0.0.1:8080") as rest:
    out = rest.refine(rgb="rgb.png", depth="depth.png", initial="initial.png",
                      intrinsics=(1066.778, 1067.487, 312.9869, 241.3109), depth_scale=0.0001, seed=0)
out.labels        # uint16 H×W, ids 1..N
out.uncertainty   # float32 H×W in [0, 1]
```

Errors are :class:`RiceError` subclasses (:mod:`rice_client.errors`): ``BadInput``,
``Unauthenticated``, ``Overloaded`` (retry after ``retry_after_s``), ``NoHealthyWorker``,
``Draining``, ``DeadlineExceeded``, …
"""

from .client import (BUDGET_FIELDS, TREE_FIELDS, GrpcClient, RefineOutput, RestClient, ScoreOutput, build_options,
                     build_request, build_score_options, build_score_request, output_from_message, prepare_images,
                     score_from_message)
from .errors import (BadInput, ConnectionFailed, DeadlineExceeded, Draining, EngineOutOfMemory, NoHealthyWorker,
                     Overloaded, RiceError, ServerError, Unauthenticated, Unavailable, WorkerFailed)

__version__ = "0.1.0"

__all__ = [
    "RestClient", "GrpcClient", "RefineOutput", "ScoreOutput",
    "RiceError", "BadInput", "Unauthenticated", "Overloaded", "EngineOutOfMemory", "Unavailable", "NoHealthyWorker",
    "Draining", "WorkerFailed", "ConnectionFailed", "DeadlineExceeded", "ServerError",
    "build_options", "build_request", "build_score_options", "build_score_request", "prepare_images",
    "output_from_message", "score_from_message", "TREE_FIELDS", "BUDGET_FIELDS", "__version__",
]
