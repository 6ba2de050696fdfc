# The alignment of every run of the operation demo: the VELO halves, the left one fixed.
# update: the decision of `kfalign align --db` (docs/conditions.md): deploy when the right
# half's Tx or Ty moved by more than 3 um from the constants in use, or its Rz by more than
# 5 of its errors; the chi2 criterion is off.
dofs: [Tx, Ty, Rz]
constraints: {fix: [Left]}
update:
  max_chi2_ndf: null
  dofs:
    - {alignables: Right, dofs: [Tx, Ty], limit: 0.003}
    - {alignables: Right, dofs: [Rz], sigma: 5}
