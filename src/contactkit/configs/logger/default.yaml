# CSV always; Weights & Biases offline unless WANDB_API_KEY is set.
wandb: true
wandb_mode: null      # null: online with a key, else offline; or force "offline"/"online"
project: contactkit
