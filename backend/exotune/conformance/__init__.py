"""The device conformance kit (docs/device-channel.md, section 7).

A server of its own that a device under test talks to: it signs with a throwaway key,
serves valid and hostile threshold documents through the twin, records what the device
reports and uploads, and judges the device by what it sees on the wire. It makes documents
the production server must never serve (tampered, out of Ω, for another device), so
``exotune.server`` never imports it (tests/unit/test_layering.py).
"""
