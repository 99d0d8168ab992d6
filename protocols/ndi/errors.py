"""Exceptions and the device error / warning code tables (ndi-capi.md §3)."""

from __future__ import annotations


class NdiProtocolError(Exception):
    """Bytes that do not form a valid Combined API message."""


class NdiCrcError(NdiProtocolError):
    """A reply (or command) whose CRC does not match its contents."""


class NdiDeviceError(NdiProtocolError):
    """The device answered ``ERRORxx``."""

    def __init__(self, code: int, text: str | None = None) -> None:
        self.code = code
        self.text = text if text is not None else error_text(code)
        super().__init__(f"NDI error 0x{code:02X}: {self.text}")


ERROR_TEXTS: dict[int, str] = {
    0x01: "Invalid command",
    0x02: "Command too long",
    0x03: "Command too short",
    0x04: "Invalid CRC calculated for command",
    0x05: "Time-out on command execution",
    0x06: "Unable to set up new communication parameters",
    0x07: "Incorrect number of command parameters",
    0x08: "Invalid port handle selected",
    0x09: "Invalid tracking priority selected (must be S, D or B)",
    0x0A: "Invalid LED selected",
    0x0B: "Invalid LED state selected (must be B, F or S)",
    0x0C: "Command is invalid while in the current mode",
    0x0D: "No tool assigned to the selected port handle",
    0x0E: "Selected port handle not initialized",
    0x0F: "Selected port handle not enabled",
    0x10: "System not initialized",
    0x11: "Unable to stop tracking",
    0x12: "Unable to start tracking",
    0x13: "Unable to initialize Tool-in-Port",
    0x14: "Invalid Position Sensor characterization parameters",
    0x15: "Unable to initialize the system",
    0x16: "Unable to start Diagnostic mode",
    0x17: "Unable to stop Diagnostic mode",
    0x19: "Unable to read device's firmware version information",
    0x1A: "Internal system error",
    0x1C: "Invalid marker activation signature",
    0x1E: "Unable to read SROM device",
    0x1F: "Unable to write to SROM device",
    0x21: "Error performing current test on specified tool",
    0x22: "Marker wavelength not supported",
    0x23: "Command parameter out of range",
    0x24: "Unable to select volume",
    0x25: "Unable to determine the system's supported features list",
    0x28: "Too many tools are enabled",
    0x2A: "No memory is available for dynamic allocation",
    0x2B: "Requested handle has not been allocated",
    0x2C: "Requested handle has become unoccupied",
    0x2D: "All handles have been allocated",
    0x2E: "Incompatible firmware versions",
    0x2F: "Invalid port description",
    0x30: "Requested port already assigned to a port handle",
    0x32: "Invalid operation for the device associated with the specified port handle",
    0x33: "Feature not available",
    0x34: "User parameter does not exist",
    0x35: "Invalid value type",
    0x36: "User parameter value is out of range",
    0x37: "User parameter array index is out of range",
    0x38: "User parameter size is incorrect",
    0x39: "Permission denied",
    0x3B: "File not found",
    0x3C: "Error writing to file",
    0x3D: "Error reading from file",
    0x40: "Tool definition file error",
    0x41: "Tool characteristics not supported",
    0x42: "Device not present",
    0xF1: "Too much environmental infrared",
    0xF4: "Unable to erase Flash SROM device",
    0xF5: "Unable to write Flash SROM device",
    0xF6: "Unable to read Flash SROM device",
}

WARNING_TEXTS: dict[int, str] = {
    0x01: "Possible hardware fault",
    0x02: "The tool violates unique geometry constraints",
    0x03: "The tool is not compatible with the other loaded tools",
    0x04: "The tool is not compatible with the other loaded tools and violates design constraints",
    0x05: "The tool does not specify a marker wavelength; the default is used",
}


def error_text(code: int) -> str:
    """Human-readable meaning of device error ``code`` (``ERRORxx``)."""
    return ERROR_TEXTS.get(code, f"Unknown error code 0x{code:02X}")


def warning_text(code: int) -> str:
    """Human-readable meaning of device warning ``code`` (``WARNINGxx``)."""
    return WARNING_TEXTS.get(code, f"Unknown warning code 0x{code:02X}")
