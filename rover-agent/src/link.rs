//! QUIC link client: connects to the station, streams frames, applies commands.
