//! Depth and point codecs for the link and recordings.
