"""Valve Lighthouse trackers without SteamVR: USB and capture decoding, calibration, pose solving."""


def __getattr__(name):
    # the pose-source registry looks this up lazily; importing it pulls in devices.trackers
    if name == "UsbLighthouseSource":
        from .source import UsbLighthouseSource
        return UsbLighthouseSource
    if name == "PcapLighthouseSource":
        from .source import PcapLighthouseSource
        return PcapLighthouseSource
    raise AttributeError(name)
