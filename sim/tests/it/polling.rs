//! The observer's step poll: called inside an interval between two samples, so that a stop
//! reaches a run with far-apart samples; it changes nothing in a run it lets go on.

use std::ops::ControlFlow;

use capsubot_sim::integrate::POLL_STEPS;
use capsubot_sim::{JobSpec, Observer, SimError, simulate, simulate_with};
use serde_json::{Value, json};

use crate::common::example;

/// A stiff LuGre ground with one output sample: every step falls between two samples.
fn one_sample_job() -> JobSpec {
    let mut v: Value = serde_json::from_str(&example("bench_lugre_ground_1s.json")).unwrap();
    v["friction"]["ground"]["sigma0"] = json!(1e12);
    v["friction"]["ground"]["sigma1"] = json!(1e6);
    v["integrator"] = json!({"method": "dopri5", "output_dt": 1.0});
    v["duration"] = json!(0.05);
    JobSpec::from_json(&v.to_string()).unwrap()
}

#[derive(Default)]
struct Counting {
    polls: Vec<u64>,
    stop_after: Option<u64>,
}

impl Observer for Counting {
    fn on_steps(&mut self, steps: u64) -> ControlFlow<()> {
        self.polls.push(steps);
        match self.stop_after {
            Some(n) if steps > n => ControlFlow::Break(()),
            _ => ControlFlow::Continue(()),
        }
    }
}

#[test]
fn polling_is_every_poll_steps_and_changes_nothing() {
    let job = one_sample_job();
    let plain = simulate(&job).unwrap();
    let mut o = Counting::default();
    let polled = simulate_with(&job, &mut o).unwrap();
    assert_eq!(
        serde_json::to_vec(&plain).unwrap(),
        serde_json::to_vec(&polled).unwrap(),
        "a poll that lets the run go on changes no bit of it"
    );
    let steps = plain.summary.steps;
    assert!(
        steps > 10 * POLL_STEPS,
        "the test needs a long interval: {steps} steps"
    );
    assert_eq!(o.polls.len() as u64, steps / POLL_STEPS, "{steps} steps");
    for (i, s) in o.polls.iter().enumerate() {
        assert_eq!(*s, (i as u64 + 1) * POLL_STEPS);
    }
}

#[test]
fn a_poll_that_breaks_cancels_inside_the_interval() {
    let job = one_sample_job();
    let mut o = Counting {
        stop_after: Some(3 * POLL_STEPS),
        ..Counting::default()
    };
    let r = simulate_with(&job, &mut o);
    match r {
        Err(SimError::Cancelled { t }) => {
            assert!(
                t > 0.0 && t < 0.05,
                "stopped inside the one interval, at {t} s"
            )
        }
        other => panic!("expected a cancel, got {other:?}"),
    }
    // Stopped at the first poll past the budget.
    assert_eq!(o.polls.last(), Some(&(4 * POLL_STEPS)));
}
