"""Which variables the authors' world-model optimizer differentiates: a check of their ninjax, not of this package.

github.com/frankroeder/DALI (commit 34374fb) builds the context encoder as a child of the world model,
``self.ctx_encoder = nets.CtxEncoder(..., name="ctx_enc")`` (``dreamerv3_compat/dreamerv3/agent.py``
line 205), and trains the world model with ``self.opt(modules, self.loss, ...)`` where
``modules = [self.encoder, self.rssm, *self.heads.values()]`` (lines 236-240). ``jaxutils.Optimizer``
differentiates with ``nj.grad(wrapped, modules)`` and applies updates to those variables only
(``jaxutils.py`` lines 380-404). This script builds the same layout with small dense modules, a loss
that reads all three, and runs the authors' own ``ninjax.grad`` on the same module list; it prints
which variables get a gradient. (The actor and critic optimizers, lines 529 and 626, take the actor
and the critic.)

Run (needs ``pip install jax``, not a dependency of this package; ``ninjax.py`` is a single file):

    git clone https://github.com/frankroeder/DALI && git -C DALI checkout 34374fb
    python studies/reports/authors_optimizer_scope.py DALI/dreamerv3_compat/dreamerv3/ninjax.py
"""

from __future__ import annotations

import argparse
import importlib.util


def load_ninjax(path: str):
    spec = importlib.util.spec_from_file_location("ninjax", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("ninjax", help="path to the authors' dreamerv3_compat/dreamerv3/ninjax.py")
    args = parser.parse_args()
    import jax
    import jax.numpy as jnp

    nj = load_ninjax(args.ninjax)

    class Dense(nj.Module):
        def __init__(self, units):
            self.units = units

        def __call__(self, x):
            return x @ self.get("kernel", jnp.ones, (x.shape[-1], self.units), jnp.float32)

    class WorldModel(nj.Module):
        def __init__(self):
            self.encoder = Dense(3, name="enc")
            self.rssm = Dense(3, name="rssm")
            self.ctx_encoder = Dense(3, name="ctx_enc")

        def loss(self, x):  # the world-model loss, with a DALI term that reads ĉ with its gradient
            return (self.rssm(self.encoder(x)) ** 2).sum() + (self.ctx_encoder(x) ** 2).sum()

        def train(self, x):
            _, params, grads = nj.grad(self.loss, [self.encoder, self.rssm])(x)
            return sorted(params), {key: float(abs(value).sum()) for key, value in grads.items()}

    wm = WorldModel(name="wm")
    x = jnp.ones((2, 4))
    _, state = nj.pure(wm.loss)({}, jax.random.PRNGKey(0), x)  # creates the variables
    (params, grads), _ = nj.pure(wm.train)(state, jax.random.PRNGKey(0), x)
    print(f"ninjax {nj.__version__}, jax {jax.__version__}")
    print("variables:", sorted(state))
    print("differentiated (|grad| summed):", grads)
    print("ctx_enc differentiated:", any(key.startswith("wm/ctx_enc/") for key in params))


if __name__ == "__main__":
    main()
