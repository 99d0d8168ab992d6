"""Wire protocols shared by the services: OpenIGTLink (``protocols.igtl``) and the NDI Combined API
(``protocols.ndi``)."""

from importlib.metadata import PackageNotFoundError, version


def package_version() -> str:
    """The installed distribution's version (``--version`` of every program, provenance in reports)."""
    try:
        return version("navreg")
    except PackageNotFoundError:
        return "0+unknown"
