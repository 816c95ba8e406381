"""cofuse's common library: estimation core, wire messages, key expressions and configuration.

Nothing in this package opens a network session or a serial port; services do that.
"""
