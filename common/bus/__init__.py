"""The Zenoh layer: session configuration, key space, message codec, publishers, liveliness."""
