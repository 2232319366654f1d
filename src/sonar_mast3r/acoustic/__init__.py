"""Acoustic reconstruction (OASIS): sonar image geometry, carving, meshes, depth rendering."""
