"""Transport-free core of octodiff: occupancy maps, their files, geometry and comparison."""
