//! The in-loop rig ([`InLoop`]: daemon core and simulated gripper on the
//! in-memory bus, in virtual time) as the tests drive it.

use proxgrip::config::Config;
use proxgrip::daemon::{Command, Record};
use proxgrip::sim::inloop::InLoop;

/// A grasp with the configured F_d and D_pd.
// Until `Command::GRASP` exists in the daemon core.
pub const GRASP: Command = Command::Grasp {
    f_d: None,
    d_pd: None,
};

/// Stepping helpers on [`InLoop`].
pub trait Rig {
    /// Steps `n` periods.
    fn run(&mut self, n: u64);

    /// Steps until `done` holds, at most `max` periods: `Some(steps taken)`
    /// when it held (on the last step too), `None` when it never did.
    ///
    /// Not called `run_until`: `InLoop`'s inherent method of that name would
    /// shadow it, and it returns `max` for both outcomes.
    fn until(&mut self, max: u64, done: impl FnMut(&InLoop, &Record) -> bool) -> Option<u64>;
}

impl Rig for InLoop {
    fn run(&mut self, n: u64) {
        for _ in 0..n {
            self.step();
        }
    }

    fn until(&mut self, max: u64, mut done: impl FnMut(&InLoop, &Record) -> bool) -> Option<u64> {
        (1..=max).find(|_| {
            let r = self.step();
            done(self, &r)
        })
    }
}

/// A rig whose core became ready within 100 periods, then settled for 20.
pub fn ready(cfg: &Config) -> InLoop {
    let mut l = InLoop::new(cfg);
    assert!(
        l.until(100, |l, _| l.core.ready()).is_some(),
        "daemon never became ready"
    );
    l.run(20);
    l
}
