# Episodes hashed 80/10/10 to train/val/test by id (contactkit.datasets.splits), no holdout.
# The jobs whose samples split this way name it in their defaults list, after _self_, at the
# stage section that splits: `- /split@samples.split: by_episode`.
by: episode_id        # group key hashed to a split (episode_id, or an episode.yaml key like tool)
fractions: {train: 0.8, val: 0.1, test: 0.1}
holdout: {}           # {split_name: [group, …]} sent to their own split
seed: 0
