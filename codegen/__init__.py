"""Code generation for the SDHL-CACC solver: the only package that imports casadi (lazily, in ``casadi_qp``)."""
