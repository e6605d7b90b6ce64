"""equibridge simulator adapters speaking bridge/PROTOCOL.md over Zenoh."""
