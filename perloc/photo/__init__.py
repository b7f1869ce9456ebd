"""What a camera makes of the light in front of it: a phone's exposure, noise, shake, glare
and JPEG (camera.py). Below both its users: the simulator's query photos (perloc.sim) and
the tuning photos perloc makes from a dataset's own images (perloc.localize)."""
