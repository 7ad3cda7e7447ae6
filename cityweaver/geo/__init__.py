"""Where things are: coordinate reference systems, JIS X 0410 mesh codes, area names."""
