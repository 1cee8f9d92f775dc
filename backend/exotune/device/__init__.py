"""The device client: runs on the exoskeleton's computer (docs/device-channel.md).

It depends only on :mod:`exotune.core`, httpx, cryptography and, optionally, paho-mqtt.
"""
