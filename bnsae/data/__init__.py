"""Cornell-format data: reading (``cornell``), point clouds (``pointcloud``),
the synthetic twin (``twin``), splits (``splits``), the default dataset
(``default``) and the real-dataset fetch helper (``fetch``)."""
