"""rlps: a parameter server for distributed reinforcement learning.

The importable surface for custom workers is the client::

    from rlps import ParameterServerClient
"""

__version__ = "0.1.0"

from rlps.client import ParameterServerClient  # noqa: E402

__all__ = ["ParameterServerClient", "__version__"]
