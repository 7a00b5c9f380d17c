# CSV always; Weights & Biases as wandb resolves it (WANDB_MODE, else online when wandb login or WANDB_API_KEY gave credentials, else offline).
wandb: true
wandb_mode: null      # null: WANDB_MODE, else online with credentials, else offline; or force offline | online | disabled
project: contactkit
