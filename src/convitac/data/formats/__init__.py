"""On-disk forms of samples: the folder format (``manifest.csv`` + images), indexed entries of
a downloaded tree (:mod:`~convitac.data.formats.index`) and the decoded memory-mapped cache
(:mod:`~convitac.data.formats.cache`)."""
