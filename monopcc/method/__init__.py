"""The MonoPCC method: losses, the structure transplant (STM), the t→s→t cycle, the EMA teacher and the
training step that puts them together (one function per paper equation)."""
