"""Everything that knows the CAN matrix (docs: CAN-MATRIX.md, dbc/rtrate.dbc).

``layout`` compiles the DBC's messages into shift-and-mask signal layouts, ``e2e`` is the
alive counter and CRC-8/SAE-J1850, ``decode`` turns sensor frames into validated samples
with the receiver verdicts, ``encode`` estimates into BRAKE_RATE payloads, ``diag`` the
diagnostics into RTRATE_DIAG pages; ``signals`` is the scaling and E2E stamping both
encoders share.
"""
