"""The potential-field risk map, Section III-B-1, and eq. (13).

- ``potential``: the paper's math. Road and obstacle potentials, the risk U at points, the
  safe set S = {U <= U_thr} on the lattice and a brute-force eq. (13) over the whole
  lattice (the reference the fast search is tested against).
- ``search``: ``SafeSetQuery``, the same eq. (13) answer found fast (obstacle cull, exact
  shortcuts, cached tables), bit for bit.
"""
