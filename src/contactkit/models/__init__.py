"""Plain ``nn.Module`` model families and their online algorithms. No Lightning."""
