//! CAN protocol: DBC-defined frames, codec, transports (filled in by the CAN issue).
