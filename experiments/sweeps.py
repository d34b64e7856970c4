"""The paper's ablations (section VI-C) and self-ensemble (VI-B), as variants made by
swapping parts: each is a few config overrides on the default recipe, no model code.

A variant: (name, overrides, what it is, the paper's row on the AV2 test set (K = 6
minFDE, brier-minFDE) for the discussion). ``reference`` is the variant the paired
comparisons are made against.
"""

from __future__ import annotations

from dataclasses import dataclass

from hgcrn_jax.configs.tiny import LANE_60


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: tuple[str, ...]
    what: str
    paper: tuple[float, float] | None = None  # (minFDE@6, brier-minFDE@6) in the paper


@dataclass(frozen=True)
class Sweep:
    name: str
    title: str
    variants: tuple[Variant, ...]
    reference: str


# Table III: scenario modeling. "static" runs as many shared GCM passes as there are
# snapshots, on the last snapshot's topology (see model.hgcrn).
MODELING = Sweep(
    "modeling",
    "Table III: heterogeneous and dynamic scenario modeling",
    (
        Variant(
            "HomoGCN-static",
            ("model.conv=homo", "model.dynamic=false"),
            "one message scheme, one topology",
            (1.46, 2.10),
        ),
        Variant(
            "HeteroGCN-static",
            ("model.dynamic=false",),
            "per-relation messages, one topology",
            (1.40, 2.04),
        ),
        Variant(
            "HomoGCN",
            ("model.conv=homo",),
            "one message scheme, a topology per snapshot",
            (1.39, 2.04),
        ),
        Variant("HeteroGCN", (), "the proposed model", (1.37, 2.00)),
    ),
    reference="HeteroGCN",
)

# Table IV: the components. The paper's GCM-3 is the av2 preset's depth; the default
# recipe (tiny) has 2 layers, so GCM-1/2/3 are set explicitly here.
COMPONENTS = Sweep(
    "components",
    "Table IV: motion encoding, GCM depth and recurrence",
    (
        # the paper's first row sees no map at all; the default decoder would still read the
        # map encoder's lane nodes (its goal pointer), so this row takes the decoder without
        # it, and the next keeps it to show what the map gives through the decoder alone
        Variant(
            "motion only",
            ("model.num_gcm_layers=0", "model.decoder=anchored"),
            "motion encoder, no GCM, no map",
            (3.03, 3.67),
        ),
        Variant(
            "motion only, lane goals",
            ("model.num_gcm_layers=0",),
            "motion encoder, no GCM; the decoder's goal pointer reads the lane nodes",
        ),
        Variant(
            "GCM-1, no motion",
            ("model.motion_encoder=none", "model.num_gcm_layers=1"),
            "one operator per snapshot, states embedded linearly",
            (1.50, 2.14),
        ),
        Variant("GCM-1", ("model.num_gcm_layers=1",), "motion encoder + 1 operator", (1.43, 2.07)),
        Variant("GCM-2", ("model.num_gcm_layers=2",), "motion encoder + 2 operators", (1.39, 2.03)),
        Variant(
            "GCM-3, non-recurrent",
            ("model.num_gcm_layers=3", "model.recurrent=false"),
            "a GCM of its own per snapshot",
            (1.41, 2.06),
        ),
        Variant("GCM-3", ("model.num_gcm_layers=3",), "the proposed model", (1.37, 2.00)),
    ),
    reference="GCM-3",
)

# Section VI-B: eight submodels "with a tiny disturbance on the network architecture and
# hyper-parameters": the hidden size, k nearest lanes and delta, each member with a seed of
# its own as well (its initial parameters and batch order), so that no two members differ
# by one graph setting alone. member-1 is the default recipe (seed 0).
ENSEMBLE = Sweep(
    "ensemble",
    "Self-ensemble: 8 submodels clustered by k-means",
    (
        Variant("member-1", (), "the default"),
        Variant("member-2", ("train.seed=11",), "another seed"),
        Variant("member-3", ("model.hidden=40", "train.seed=13"), "wider"),
        Variant("member-4", ("model.hidden=24", "train.seed=14"), "narrower"),
        Variant("member-5", ("graph.k_nearest=5", "train.seed=15"), "one more nearest lane node"),
        Variant("member-6", ("graph.k_nearest=3", "train.seed=16"), "one fewer nearest lane node"),
        Variant("member-7", ("graph.delta_aa=36.0", "train.seed=17"), "a wider agent-agent delta"),
        Variant("member-8", ("graph.delta_aa=24.0", "train.seed=12"), "a narrower one"),
    ),
    reference="member-1",
)

SWEEPS: dict[str, Sweep] = {s.name: s for s in (MODELING, COMPONENTS, ENSEMBLE)}

# --quick: a whole sweep at toy size (60 m lanes, 16 features, one operator, 3 steps) in a few
# minutes: what the tests run
QUICK = (
    *LANE_60,
    "model.hidden=16",
    "model.num_gcm_layers=1",
    "train.batch_size=4",
    "train.epochs=1",
    "train.max_steps=3",
    "train.warmup_steps=1",
    "train.checkpoint_every=1000",
)
