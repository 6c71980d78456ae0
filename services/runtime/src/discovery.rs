//! Discovery of the topics and nodes of a domain (for tools): names, payload types, sizes, QoS, participants.
