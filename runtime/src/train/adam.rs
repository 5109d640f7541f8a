//! Adam, written out so that its moments can be checkpointed and resumed exactly.

use candle_core::{backprop::GradStore, Result, Tensor, Var};

pub struct Adam {
    pub names: Vec<String>,
    pub vars: Vec<Var>,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
    pub t: u64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    pub fn new(named: Vec<(String, Var)>) -> Result<Adam> {
        let (names, vars): (Vec<_>, Vec<_>) = named.into_iter().unzip();
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        let m = vars.iter().map(zeros).collect::<Result<Vec<_>>>()?;
        let v = vars.iter().map(zeros).collect::<Result<Vec<_>>>()?;
        Ok(Adam { names, vars, m, v, t: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8 })
    }

    /// Names of the variables that got no gradient (a detached op upstream).
    pub fn missing(&self, grads: &GradStore) -> Vec<String> {
        self.vars.iter().zip(&self.names).filter(|(v, _)| grads.get(v.as_tensor()).is_none()).map(|(_, n)| n.clone()).collect()
    }

    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for i in 0..self.vars.len() {
            let Some(g) = grads.get(self.vars[i].as_tensor()) else { continue };
            // Detached: gradients carry the step's graph, and moments that kept it would
            // chain every step's graph into memory.
            let g = g.detach();
            self.m[i] = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?.detach();
            self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let mhat = (&self.m[i] / c1)?;
            let vhat = (&self.v[i] / c2)?;
            let upd = (mhat / (vhat.sqrt()? + self.eps)?)?;
            let new = (self.vars[i].as_tensor().detach() - (upd * lr)?)?;
            self.vars[i].set(&new)?;
        }
        Ok(())
    }
}
