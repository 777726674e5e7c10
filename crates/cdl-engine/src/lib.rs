//! The interface of cdl's batched environment engines (`cdl-chemical`, `cdl-physical`).
//!
//! An engine steps `B` environments at once with one seeded stream each. Observations are
//! `f32 [B, d]` (categorical values as float class indices), actions one `i64` per env,
//! goals `i64 [B, g]`, and episodes use gymnasium's NEXT_STEP autoreset: an env that returned
//! `truncated` (or `terminated`) ignores its next action, resets and returns reward 0. Every
//! method checks its buffers' sizes and returns the engine's error, naming the argument, before
//! any env changes. Each engine implements the trait, and a generic test
//! (`cdl-chemical/tests/engine.rs`) holds both to one contract, so these methods cannot differ
//! between engines.

/// The buffers one [`BatchedEngine::step`] writes, each with one row per env.
#[derive(Debug)]
pub struct StepOutput<'a> {
    /// `[B, d]` observations after the step.
    pub obs: &'a mut [f32],
    /// `[B]` rewards.
    pub reward: &'a mut [f64],
    /// `[B]` terminated flags.
    pub terminated: &'a mut [bool],
    /// `[B]` truncated flags.
    pub truncated: &'a mut [bool],
}

/// A batch of environments stepped together (see the crate documentation).
pub trait BatchedEngine {
    /// The engine's error type; its messages name the argument at fault.
    type Error: std::error::Error;

    /// The number of environments `B`.
    fn num_envs(&self) -> usize;
    /// The number of state variables `d`.
    fn num_variables(&self) -> usize;
    /// The number of goal entries `g` per env.
    fn goal_size(&self) -> usize;
    /// Reset the envs selected by `mask` (all if `None`), reseeding env `i` with `seeds[i]`
    /// first where given.
    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> Result<(), Self::Error>;
    /// Write the current observations `[B, d]` into `obs`.
    fn observe(&self, obs: &mut [f32]) -> Result<(), Self::Error>;
    /// One step of every env with `actions` `[B]`.
    fn step(&mut self, actions: &[i64], out: StepOutput<'_>) -> Result<(), Self::Error>;
    /// Put env `i` into state `obs[i]` (`[B, d]`) and start a fresh episode there.
    fn set_state(&mut self, obs: &[f32]) -> Result<(), Self::Error>;
    /// The goals `[B, g]`.
    fn goals(&self) -> Vec<i64>;
    /// Replace the goals `[B, g]`.
    fn set_goals(&mut self, goals: &[i64]) -> Result<(), Self::Error>;
    /// Steps taken in each env's current episode `[B]`.
    fn elapsed_steps(&self) -> Vec<u32>;
}
