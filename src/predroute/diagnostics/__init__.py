"""Diagnostics of a frozen encoder: what its visual stream holds and what its forecast says.

Modules (import the one you need; this package imports nothing itself, so `import
predroute.diagnostics` stays cheap):

- `rank`: effective rank of token features on a fixed sample (Appendix B.3).
- `probes`: frozen ridge probes, closed-form ridge and R^2 (Appendix B.3).
- `decoder`: pixel decoder, decoded forecasts and gap closure (Appendix B.2, eq. B.2).
- `credit`: where forecast credit lands (Appendix C.1).
"""
