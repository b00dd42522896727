"""tread-local: relabel robot demonstration datasets with a local vision-language model."""

from importlib.metadata import PackageNotFoundError, version

# Before anything imports torchvision: PyPI's torchvision beside a CPU torch (tread_local/_torchvision_fix.py),
# in every process that imports tread-local first, so a plain `pip install .` runs on a CPU machine too.
# scripts/setup.sh's .pth file does the same for the processes that never import it (vLLM's engine core).
from tread_local import _torchvision_fix  # noqa: F401

try:
    __version__ = version("tread-local")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
