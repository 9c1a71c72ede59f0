"""A transformer query-decoder layer shared by the agent, map, motion and planning heads."""

from __future__ import annotations

from torch import Tensor, nn

from model.nn.encoder import FFN

__all__ = ["QueryDecoderLayer"]


class QueryDecoderLayer(nn.Module):
    """Self-attention among queries, global cross-attention to a memory, FFN; post-norm.

    Positional embeddings are added to queries and keys (not to values), DETR style.
    """

    def __init__(self, dim: int, heads: int, ffn_ratio: int = 4, dropout: float = 0.0, self_attn: bool = True) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True) if self_attn else None
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = FFN(dim, dim * ffn_ratio, dropout)
        self.norm1 = nn.LayerNorm(dim) if self_attn else None
        self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim)

    def forward(self, query: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor,
                memory_mask: Tensor | None = None) -> Tensor:
        """Args:
            query, query_pos: ``(B, Q, D)``.
            memory, memory_pos: ``(B, M, D)``.
            memory_mask: ``(B, M)`` bool, True for real entries (None: all real).
        Returns:
            ``(B, Q, D)``.
        """
        if self.self_attn is not None:
            q = query + query_pos
            query = self.norm1(query + self.self_attn(q, q, query, need_weights=False)[0])
        pad = None if memory_mask is None else ~memory_mask
        out = self.cross_attn(query + query_pos, memory + memory_pos, memory, key_padding_mask=pad,
                              need_weights=False)[0]
        query = self.norm2(query + out)
        return self.norm3(query + self.ffn(query))
