"""ACT as the learned local branch of the prior-method comparison (paper §4.2, App. B): the CVAE model
(`model`), its training and checkpoint (`train`), the fixed-scheduler controller (`controller`), and the
`act_rho<r>` evaluation conditions (`conditions`)."""
