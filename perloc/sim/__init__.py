"""The built-in offline world: a seeded synthetic city and a loopback street-view server."""
