"""One file per learning method; all train the shared GaussianPolicy through lga.train."""
