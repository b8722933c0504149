"""Client for the sweep service, and its policies run on board with numpy."""

from .client import ApiError, Client, FINAL_STATES
from .policy import ACTIONS, IntegrityError, Policy, parameters_sha256
from .sensor import InvalidInput, observation_len
from .signing import SignatureError, canonical_bytes, verify_document

__all__ = ["ACTIONS", "ApiError", "Client", "FINAL_STATES", "IntegrityError", "InvalidInput", "Policy",
           "SignatureError", "canonical_bytes", "observation_len", "parameters_sha256", "verify_document"]
__version__ = "0.1.0"
