"""Scene-graph head `AGRNN` (VS-GAT adaptation), one GNN round (SPEC §5.1, §5.3, §5.6).

Key names: `grnn1.gnn.apply_h_h_edge.{edge_fc,edge_fc_lang,kernel1}`,
`grnn1.gnn.apply_edge_attn1.{attn_fc,attn_fc_lang}`, `grnn1.gnn.apply_h_node.{node_fc,
node_fc_lang}`, `edge_readout.classifier.layers.{0.L0,1.L1}`. Every MLP block is
Linear -> activation -> Dropout (also after the last layer). Single graph per call; message
passing is fully connected without self loops, readout on instrument -> tissue edges.
"""
import torch
from torch import nn

from . import cbs
from .spatial import edge_pairs


class MLP(nn.Module):
    """`layers.{i}` = Sequential(L{i}: Linear, A{i}: activation, D{i}: Dropout)."""

    def __init__(self, sizes, activations, dropout):
        super().__init__()
        self.layers = nn.ModuleList()
        for i in range(len(sizes) - 1):
            block = nn.Sequential()
            block.add_module(f"L{i}", nn.Linear(sizes[i], sizes[i + 1]))
            act = activations[i]
            if act == "relu":
                block.add_module(f"A{i}", nn.ReLU())
            elif act == "lrelu":
                block.add_module(f"A{i}", nn.LeakyReLU(0.2))
            if dropout:
                block.add_module(f"D{i}", nn.Dropout(dropout))
            self.layers.append(block)

    def forward(self, x):
        for block in self.layers:
            x = block(x)
        return x


class EdgeApply(nn.Module):
    def __init__(self, feat, word, spatial, dropout, use_cbs):
        super().__init__()
        self.use_cbs = use_cbs
        self.edge_fc = MLP([2 * feat + spatial, feat], ["relu"], dropout)
        self.edge_fc_lang = MLP([2 * word, feat], ["relu"], dropout)
        if use_cbs:
            # one channel, along the whole [src | spatial | dst] vector (SPEC §9.7)
            self.kernel1 = cbs.depthwise_conv1d(1)


class EdgeAttention(nn.Module):
    def __init__(self, feat, dropout):
        super().__init__()
        self.attn_fc = MLP([feat, 1], ["lrelu"], dropout)
        self.attn_fc_lang = MLP([feat, 1], ["lrelu"], dropout)


class NodeApply(nn.Module):
    def __init__(self, feat, word, dropout):
        super().__init__()
        self.node_fc = MLP([2 * feat, feat], ["relu"], dropout)
        self.node_fc_lang = MLP([2 * word, word], ["relu"], dropout)


class GNN(nn.Module):
    def __init__(self, feat, word, spatial, dropout, use_cbs):
        super().__init__()
        self.apply_h_h_edge = EdgeApply(feat, word, spatial, dropout, use_cbs)
        self.apply_edge_attn1 = EdgeAttention(feat, dropout)
        self.apply_h_node = NodeApply(feat, word, dropout)


class GRNN(nn.Module):
    def __init__(self, feat, word, spatial, dropout, use_cbs):
        super().__init__()
        self.gnn = GNN(feat, word, spatial, dropout, use_cbs)


class EdgeReadout(nn.Module):
    def __init__(self, in_dim, hidden, classes, dropout):
        super().__init__()
        self.classifier = MLP([in_dim, hidden, classes], ["relu", None], dropout)


class AGRNN(nn.Module):
    def __init__(self, feat=512, word=300, spatial=16, readout_hidden=512, classes=13, dropout=0.3, use_cbs=True):
        super().__init__()
        self.grnn1 = GRNN(feat, word, spatial, dropout, use_cbs)
        self.edge_readout = EdgeReadout(2 * feat + 2 * word + spatial, readout_hidden, classes, dropout)
        self.use_cbs = use_cbs

    def set_sigma(self, sigma: float, k: int = 3):
        cbs.set_kernel(self.grnn1.gnn.apply_h_h_edge.kernel1, cbs.log_1d(sigma, k))

    def forward(self, v, spatial, w, labels):
        """v [N,F] node features, spatial [N(N-1),16] (src outer, dst inner), w [N,W] word vectors,
        labels [N] (0 = tissue). Returns logits [#tissue·#instruments, classes], readout order."""
        g = self.grnn1.gnn
        n = v.shape[0]
        pairs = edge_pairs(n)
        src = torch.tensor([p[0] for p in pairs], dtype=torch.long)
        dst = torch.tensor([p[1] for p in pairs], dtype=torch.long)
        u = torch.cat([v[src], spatial, v[dst]], 1)
        if self.use_cbs:
            u = g.apply_h_h_edge.kernel1(u.unsqueeze(1)).squeeze(1)
        e = g.apply_h_h_edge.edge_fc(u)
        l = g.apply_h_h_edge.edge_fc_lang(torch.cat([w[src], w[dst]], 1))
        a = g.apply_edge_attn1.attn_fc(e).squeeze(1)
        a_lang = g.apply_edge_attn1.attn_fc_lang(l).squeeze(1)
        z = torch.zeros_like(v)
        z_lang = torch.zeros_like(w)
        for j in range(n):
            inc = (dst == j).nonzero().squeeze(1)  # incoming edges of j, ascending src
            alpha = torch.softmax(a[inc], 0)
            alpha_lang = torch.softmax(a_lang[inc], 0)
            z[j] = (alpha[:, None] * (v[src[inc]] + e[inc])).sum(0)
            z_lang[j] = (alpha_lang[:, None] * w[src[inc]]).sum(0)
        v_new = g.apply_h_node.node_fc(torch.cat([v, z], 1))
        w_new = g.apply_h_node.node_fc_lang(torch.cat([w, z_lang], 1))
        index = {p: k for k, p in enumerate(pairs)}
        rows = []
        tissues = [i for i in range(n) if int(labels[i]) == 0]
        instruments = [i for i in range(n) if int(labels[i]) != 0]
        for t in tissues:
            for i in instruments:
                s_it = spatial[index[(i, t)]]  # the (src=i, dst=t) message-passing edge
                rows.append(torch.cat([v_new[t], w_new[t], s_it, w_new[i], v_new[i]]))
        return self.edge_readout.classifier(torch.stack(rows))


def readout_pairs(labels):
    """(instrument, tissue) of each output row."""
    n = len(labels)
    return [(i, t) for t in range(n) if int(labels[t]) == 0 for i in range(n) if int(labels[i]) != 0]
