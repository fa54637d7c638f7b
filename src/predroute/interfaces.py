"""Prediction interfaces: where the forecast is read out (Section 3.2, Appendix A.1, B.1, C.2, F).

This is the one module the controlled ViT and the VLA share. It takes token tensors and RoPE
positions, never a particular backbone:

- readout site (`PredictionInterface`):
  - "vision":  z_i = v~_i, the contextualized patch token (direct same-position route, eq. F.5);
  - "special": z_i = s~_i + p_i, a contextualized special token plus a learned position query p_i
    added after contextualization (attention-mediated route only);
  - "aligned": z_i = s~_i + p_i + gamma * v~_i (Appendix C.2); `gamma` is a plain attribute, so an
    evaluation can switch the path off (gamma = 0) without retraining;
- head H_psi: token-wise LayerNorm + Linear, r^_i = H_psi(z_i) (optionally an MLP, for the VLA);
- special-token position schemes (`special_positions`): "learned" (no positional address: every
  special token sits at one shared RoPE index, so only its learned embedding identifies it),
  "native" (cumulative: the index after the preceding tokens, D + n_lang + i in the VLA prefix) and
  "anchored" (special token i at index n_visual + i: offset n_visual to visual position i for every
  i and every prompt, Appendix F.3).

`readout_route` (Appendix C.4 and the shuffled-route reference of C.1) changes only the backward
pass of the visual tokens that the head reads; it is applied through `predroute.routing.route`.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from predroute.errors import UserError

READOUT_SITES = ("vision", "special", "aligned")
SPECIAL_INDEX = ("learned", "native", "anchored")


def special_positions(scheme: str, n_special: int, n_visual: int, native_start: int | Tensor | None = None,
                      device: torch.device | None = None) -> Tensor:
    """RoPE indices (M,) of M special tokens placed after n_visual visual positions (Appendix F.3).

    native_start may be a per-sample (B, 1) tensor (the VLA's valid prefix lengths): native indices
    are then (B, M); anchored ones stay (M,), the same for every prompt.

    anchored: n_visual + i; native: native_start + i (default native_start = n_visual, i.e. right
    after the visual tokens; the VLA passes D + n_lang); learned: n_visual for every token.
    """
    i = torch.arange(n_special, device=device)
    if scheme == "anchored":
        return n_visual + i
    if scheme == "native":
        return (n_visual if native_start is None else native_start) + i
    if scheme == "learned":
        return torch.full((n_special,), n_visual, dtype=torch.long, device=device)
    raise UserError(f"special_index: unknown scheme {scheme!r}; expected one of {', '.join(SPECIAL_INDEX)}")


class SpecialTokens(nn.Module):
    """M learned special tokens S = [s_1 .. s_M] appended to the sequence (Appendix B.1)."""

    def __init__(self, n_special: int, width: int):
        super().__init__()
        self.tokens = nn.Parameter(torch.empty(1, n_special, width))
        nn.init.trunc_normal_(self.tokens, std=0.02)

    def forward(self, batch: int) -> Tensor:  # -> (B, M, D)
        return self.tokens.expand(batch, -1, -1)


class PredictionHead(nn.Module):
    """H_psi: token-wise LayerNorm + Linear, (B, N, D) -> (B, N, Dt) (Appendix B.1).

    `hidden` > 0 inserts Linear(D, hidden) + GELU before the output layer: the VLA's MLP head
    (2048 wide, Appendix D.1). Every variant acts on each token alone.
    """

    def __init__(self, width: int, target_dim: int, hidden: int = 0):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.hidden = nn.Sequential(nn.Linear(width, hidden), nn.GELU()) if hidden else None
        self.linear = nn.Linear(hidden or width, target_dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, z: Tensor) -> Tensor:
        h = self.norm(z)
        return self.linear(self.hidden(h) if self.hidden is not None else h)


class PredictionInterface(nn.Module):
    """Readout site + head: contextualized tokens -> predicted residuals r^ (B, N, Dt).

    n_targets is N, the number of forecast targets; the special and aligned sites own M = n_targets
    special tokens and position queries (the aligned path needs M = N visual tokens to add).
    """

    def __init__(self, site: str, n_targets: int, width: int, target_dim: int, gamma: float = 0.0,
                 head_hidden: int = 0):
        super().__init__()
        if site not in READOUT_SITES:
            raise UserError(f"interface: unknown readout site {site!r}; expected one of {', '.join(READOUT_SITES)}")
        self.site, self.n_targets = site, n_targets
        self.gamma = float(gamma)
        self.special = SpecialTokens(n_targets, width) if site != "vision" else None
        self.position_query = None
        if site != "vision":
            self.position_query = nn.Parameter(torch.empty(1, n_targets, width))
            nn.init.trunc_normal_(self.position_query, std=0.02)
        self.head = PredictionHead(width, target_dim, head_hidden)

    @property
    def uses_special(self) -> bool:
        return self.special is not None

    def readout_tokens(self, visual: Tensor, special: Tensor | None, readout_route: str = "native",
                       perm: Tensor | None = None) -> Tensor:
        """z (B, N, D) from visual v~ (B, N, D) and special s~ (B, M, D) tokens (Sections 3.2, 4)."""
        if self.site != "special":
            visual = _routed(visual, readout_route, perm)
        if self.site == "vision":
            return visual
        if special is None:
            raise ValueError(f"the {self.site!r} interface reads special tokens; got none")
        z = special + self.position_query
        # gamma == 0 skips the path entirely: the aligned model is then the special-token model.
        return z + self.gamma * visual if self.site == "aligned" and self.gamma != 0.0 else z

    def forward(self, visual: Tensor, special: Tensor | None, readout_route: str = "native",
                perm: Tensor | None = None) -> Tensor:  # -> r^ (B, N, Dt)
        return self.head(self.readout_tokens(visual, special, readout_route, perm))


def _routed(x: Tensor, mode: str, perm: Tensor | None) -> Tensor:
    if mode == "native":
        return x  # the plain computation: the routing operators are not even imported
    from predroute.routing import route

    return route(x, mode, perm)
