"""wheelchair-perception: the RGB-D perception daemon of an autonomous wheelchair."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("wheelchair-perception")
except PackageNotFoundError:  # run from a source tree that is not installed
    __version__ = "0+unknown"
