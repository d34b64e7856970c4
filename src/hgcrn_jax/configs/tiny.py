"""AV2-format data at a size a 2-core CPU trains in minutes: a smaller agent crop and a
coarser lane spacing, budgets at the 99th percentile of 600 scenes of the embedded
training split (``preprocess --fit-budgets --fit-limit 600``), a 32-wide model. The
default of ``make train``. Lane pieces are kept 150 m around the focal agent, so that a
25 m/s car's end in 6 s lies on the map (``experiments/results/quality.md``, row
lane_reach). Every mode is kept on the road all along its path, not only at its goal
(``train.lambda_road_path``, row road_path). The tests train at ``LANE_60``, the crop
before, which is smaller."""

from hgcrn_jax.config import Config, GraphConfig, ModelConfig, TrainConfig

NAME = "tiny"
# the lane crop of 60 m and its budgets (the 99th percentile of the 600 training scenes):
# the tiny and standard presets' before, and the tests' (each as ``--set``)
LANE_60 = (
    "graph.lane_radius=60",
    "graph.max_lanes=384",
    "graph.max_e0=384",
    "graph.max_map_edges=384",
)


def get_config() -> Config:
    return Config(
        NAME,
        graph=GraphConfig(
            agent_radius=50.0,
            lane_radius=150.0,
            lane_spacing=6.0,
            k_nearest=4,
            delta_aa=30.0,
            max_agents=48,
            max_lanes=1216,
            max_e0=1344,
            max_e1=576,
            max_e3=512,
            max_map_edges=1344,
        ),
        # lane candidates: experiments/results/lane_candidates.md
        model=ModelConfig(hidden=32, num_gcm_layers=2, lane_candidates=128),
        # the on-road term over the paths: experiments/results/quality.md, row road_path
        train=TrainConfig(
            batch_size=32,
            epochs=8,
            lr=2e-3,
            warmup_steps=50,
            checkpoint_every=100,
            lambda_road_path=1.0,
        ),
    )
