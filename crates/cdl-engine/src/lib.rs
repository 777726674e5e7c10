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
//!
//! The engines also know their exact causal graph over the `d` state variables, in the
//! project's one convention: a row-major `(d, d + 1)` boolean matrix, `G[j, i]` for
//! `s_i(t) -> s_j(t+1)` and `G[j, d]` for `a(t) -> s_j(t+1)`; **row = effect, column = cause,
//! last column = the action**.
//!
//! # Example
//!
//! A rollout written once for every engine, run here on a toy engine of `B` counters (the
//! action is added to the counter, episodes last 3 steps):
//!
//! ```
//! use cdl_engine::{BatchedEngine, StepOutput};
//!
//! /// Steps `engine` `steps` times with `actions` and returns the summed rewards.
//! fn rollout<E: BatchedEngine>(engine: &mut E, actions: &[i64], steps: usize) -> f64 {
//!     let b = engine.num_envs();
//!     let mut obs = vec![0.0; b * engine.num_variables()];
//!     let (mut reward, mut terminated, mut truncated) =
//!         (vec![0.0; b], vec![false; b], vec![false; b]);
//!     let mut total = 0.0;
//!     for _ in 0..steps {
//!         let out = StepOutput {
//!             obs: &mut obs,
//!             reward: &mut reward,
//!             terminated: &mut terminated,
//!             truncated: &mut truncated,
//!         };
//!         engine.step(actions, out).expect("one action per env");
//!         total += reward.iter().sum::<f64>();
//!     }
//!     total
//! }
//!
//! /// `B` counters; reward 1 while a counter is on its goal.
//! struct Counters {
//!     value: Vec<i64>,
//!     goal: Vec<i64>,
//!     steps: Vec<u32>,
//! }
//!
//! impl BatchedEngine for Counters {
//!     type Error = std::fmt::Error;
//!     fn num_envs(&self) -> usize { self.value.len() }
//!     fn num_variables(&self) -> usize { 1 }
//!     fn goal_size(&self) -> usize { 1 }
//!     fn reset(&mut self, _seeds: Option<&[u64]>, mask: Option<&[bool]>) -> Result<(), Self::Error> {
//!         for i in (0..self.value.len()).filter(|&i| mask.is_none_or(|m| m[i])) {
//!             (self.value[i], self.steps[i]) = (0, 0);
//!         }
//!         Ok(())
//!     }
//!     fn observe(&self, obs: &mut [f32]) -> Result<(), Self::Error> {
//!         obs.iter_mut().zip(&self.value).for_each(|(o, &v)| *o = v as f32);
//!         Ok(())
//!     }
//!     fn step(&mut self, actions: &[i64], out: StepOutput<'_>) -> Result<(), Self::Error> {
//!         for i in 0..self.value.len() {
//!             if self.steps[i] == 3 {
//!                 // NEXT_STEP autoreset: the action is ignored, the reward is 0.
//!                 (self.value[i], self.steps[i], out.reward[i]) = (0, 0, 0.0);
//!             } else {
//!                 self.value[i] += actions[i];
//!                 self.steps[i] += 1;
//!                 out.reward[i] = (self.value[i] == self.goal[i]) as u8 as f64;
//!             }
//!             out.obs[i] = self.value[i] as f32;
//!             out.terminated[i] = false;
//!             out.truncated[i] = self.steps[i] == 3;
//!         }
//!         Ok(())
//!     }
//!     fn set_state(&mut self, obs: &[f32]) -> Result<(), Self::Error> {
//!         self.value = obs.iter().map(|&o| o as i64).collect();
//!         self.steps.fill(0);
//!         Ok(())
//!     }
//!     fn goals(&self) -> Vec<i64> { self.goal.clone() }
//!     fn set_goals(&mut self, goals: &[i64]) -> Result<(), Self::Error> {
//!         self.goal = goals.to_vec();
//!         Ok(())
//!     }
//!     fn elapsed_steps(&self) -> Vec<u32> { self.steps.clone() }
//! }
//!
//! let mut engine = Counters { value: vec![0; 2], goal: vec![2, 5], steps: vec![0; 2] };
//! // Counter 0 passes its goal 2 at step 2 of each 3-step episode; counter 1 never reaches 5.
//! assert_eq!(rollout(&mut engine, &[1, 1], 7), 2.0);
//! assert_eq!(engine.elapsed_steps(), [3, 3]);
//! ```

#![warn(missing_docs)]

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
