"""The Python client of the service, re-exported from the ``rice-client`` distribution.

The code lives in ``clients/python/rice_client`` (``pip install ./clients/python``: no torch,
no server dependencies); this module keeps ``from service.client import RestClient, GrpcClient,
RiceError`` working for code that has the server installed. See :mod:`rice_client`.
"""

from __future__ import annotations

from rice_client import *  # noqa: F401,F403
from rice_client import __all__  # noqa: F401
from rice_client.client import ImageInput  # noqa: F401
