"""Plant model definitions (CSTR, distillation train) and their export into FMI 3.0 Model Exchange FMUs."""
