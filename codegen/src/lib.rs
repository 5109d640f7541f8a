//! `sam-codegen`: compiles a validated SAM spec into Rust kernels specialised to its static
//! sizes. The emitters are the subject of issue 3; until they land this crate only exposes
//! the static sizes a generated module is specialised to, so that the runtime's build can
//! already depend on it.

use sam_spec::Spec;

/// The sizes a generated module is specialised to (everything but the spatial size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StaticSizes {
    pub d_model: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub mlp_hidden: usize,
    pub latents: usize,
    pub queries: usize,
}

impl StaticSizes {
    pub fn of(spec: &Spec) -> StaticSizes {
        StaticSizes {
            d_model: spec.d_model(),
            heads: spec.latent.heads,
            head_dim: spec.head_dim(),
            mlp_hidden: spec.latent.mlp_hidden,
            latents: spec.latent.latents,
            queries: spec.latent.queries,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_of_the_paper_spec() {
        let s = StaticSizes::of(&Spec::shipped("sam").unwrap());
        assert_eq!((s.d_model, s.heads, s.head_dim, s.latents, s.queries), (256, 8, 32, 128, 1024));
    }
}
