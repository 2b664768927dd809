//! [`Config::violations`]: every section's own check in file order, then
//! the bounds between sections and the stability of the controller.

use super::check::{Checker, Rule, Violation};
use super::stability::k_i_max;
use super::{Config, SafeState};

impl Config {
    /// Every violation, in the order the first one is reported.
    pub(super) fn violations(&self) -> Vec<Violation> {
        let mut c = Checker::new();
        self.gripper.check(&mut c.scope("gripper"));
        self.control.check(&mut c.scope("control"));
        self.sensor.check(&mut c.scope("sensor"));
        self.object.check(&mut c.scope("object"));
        self.sim.check(&mut c.scope("sim"), self.drive.protocol);
        self.check_safety(&mut c);
        if Rule::Positive.holds(self.control.period) {
            self.stability(&mut c.scope(""));
        }
        self.check_api(&mut c);
        self.check_telemetry(&mut c);
        if let Err(v) = self.rt.validate() {
            c.push(v);
        }
        self.check_period(&mut c);
        if let Err(v) = self.cycle.validate(self.control.period, self.can.base_id) {
            c.push(v);
        }
        if let Err(v) = self.drive.validate(&self.drive_context()) {
            c.push(v);
        }
        if let Err(v) = self.can.validate() {
            c.push(v);
        }
        c.into_violations()
    }

    /// What the drive section is checked against.
    fn drive_context(&self) -> crate::drive::DriveContext {
        let k = &self.control;
        crate::drive::DriveContext {
            period_s: k.period,
            force_limit: k.force_limit,
            cycle_sync: self.cycle.mode == crate::daemon::cycle::CycleMode::Sync,
            sync_cob_id: self.cycle.sync_cob_id,
            base_id: self.can.base_id,
            id_span: crate::can::spec::ID_SPAN,
            hold_open: self.safety.safe_state == SafeState::HoldOpen,
            travel_min: self.gripper.travel_min,
            travel_max: self.gripper.travel_max,
            k_i_max: k_i_max(self),
            d_i_max: 2.0 * k.deformation.zeta * (self.gripper.finger_mass * k_i_max(self)).sqrt(),
            k_i_floor: k.deformation.k_i_floor,
        }
    }

    /// `[rt] period_ns` may still be written, but only as `control.period`
    /// ([`Config::period_ns`]).
    fn check_period(&self, c: &mut Checker) {
        if self.control.period.is_finite() && self.rt.period_ns != self.period_ns() {
            c.scope("rt").fail(
                "period_ns",
                self.rt.period_ns,
                "equal to control.period (the loop runs at the controller's period)",
            );
        }
    }

    /// The `[safety]` keys and their bounds against `[control]` and `[can]`.
    fn check_safety(&self, c: &mut Checker) {
        use Rule::*;
        let mut c = c.scope("");
        let (k, d) = (&self.control, &self.control.deformation);
        let f = &self.safety;
        c.num("safety.e2e_window_ms", f.e2e_window_ms, Positive);
        if !(1..=crate::daemon::fault::E2E_THRESHOLD_MAX).contains(&f.e2e_error_threshold) {
            c.fail(
                "safety.e2e_error_threshold",
                f.e2e_error_threshold,
                "an integer in 1..=64",
            );
        }
        c.nums(&[
            ("safety.settle_velocity", f.settle_velocity, Positive),
            ("safety.settle_time_ms", f.settle_time_ms, NonNegative),
            ("safety.settle_k_i_rate", f.settle_k_i_rate, Positive),
            ("safety.f_d_max", f.f_d_max, Positive),
            (
                "safety.approach_timeout_ms",
                f.approach_timeout_ms,
                NonNegative,
            ),
            ("safety.d_pd_max", f.d_pd_max, NonNegative),
            ("safety.hold_kp", f.hold_kp, NonNegative),
            ("safety.hold_kd", f.hold_kd, NonNegative),
            ("safety.hold_force_limit", f.hold_force_limit, Positive),
            ("safety.open_tolerance", f.open_tolerance, Positive),
        ]);
        if f.hold_force_limit.is_finite() && f.hold_force_limit > k.force_limit {
            c.fail(
                "safety.hold_force_limit",
                f.hold_force_limit,
                "at most control.force_limit",
            );
        }
        if d.f_d.is_finite() && f.f_d_max.is_finite() && d.f_d > f.f_d_max {
            c.fail("control.deformation.f_d", d.f_d, "at most safety.f_d_max");
        }
        if f.f_d_max.is_finite() && k.force_limit.is_finite() && f.f_d_max > k.force_limit {
            c.fail(
                "safety.f_d_max",
                f.f_d_max,
                "at most control.force_limit (a grasp force the drives may not give)",
            );
        }
        c.num(
            "safety.drive_enable_timeout_ms",
            f.drive_enable_timeout_ms,
            Positive,
        );
        // Also the post-clear grace in which the drives' own latched faults
        // are not looked at again (the feedback age always is). It must
        // reach can.command_watchdog_ms (<= 1000) with room for a slow
        // drive's enable: 5 s.
        if f.drive_enable_timeout_ms.is_finite() && f.drive_enable_timeout_ms > 5000.0 {
            c.fail(
                "safety.drive_enable_timeout_ms",
                f.drive_enable_timeout_ms,
                "at most 5000 ms (also the grace after a clear in which the drives' own \
                 latched faults are not looked at again)",
            );
        }
        if f.drive_enable_timeout_ms.is_finite()
            && self.can.command_watchdog_ms.is_finite()
            && f.drive_enable_timeout_ms < self.can.command_watchdog_ms
        {
            c.fail(
                "safety.drive_enable_timeout_ms",
                f.drive_enable_timeout_ms,
                "at least can.command_watchdog_ms (a drive needs some periods to report Enabled)",
            );
        }
        c.num("safety.min_object_width", f.min_object_width, Positive);
        let cw = self.can.command_watchdog_ms;
        for (key, v) in [
            ("can.sensor_timeout_ms", self.can.sensor_timeout_ms),
            ("can.feedback_timeout_ms", self.can.feedback_timeout_ms),
        ] {
            if v.is_finite() && cw.is_finite() && v >= cw {
                c.fail(
                    key,
                    v,
                    "below can.command_watchdog_ms (the daemon must see a lost stream before the drives' watchdog acts)",
                );
            }
        }
        if matches!(&f.latch_file, Some(p) if p.as_os_str().is_empty()) {
            c.fail("safety.latch_file", "\"\"", "a file path");
        }
        if d.d_pd.is_finite() && f.d_pd_max.is_finite() && d.d_pd > f.d_pd_max {
            c.fail(
                "control.deformation.d_pd",
                d.d_pd,
                "at most safety.d_pd_max",
            );
        }
    }

    /// The `[api]` keys.
    fn check_api(&self, c: &mut Checker) {
        let mut c = c.scope("");
        let a = &self.api;
        if a.socket.as_os_str().is_empty() {
            c.fail("api.socket", "\"\"", "a socket path");
        }
        if a.socket_mode > 0o777 {
            c.fail(
                "api.socket_mode",
                format!("{:o}", a.socket_mode),
                "a file mode <= 0o777",
            );
        }
        if !(64..=1 << 20).contains(&a.max_request_bytes) {
            c.fail(
                "api.max_request_bytes",
                a.max_request_bytes,
                "64 to 1048576",
            );
        }
        if !(1..=1024).contains(&a.max_clients) {
            c.fail("api.max_clients", a.max_clients, "1 to 1024");
        }
        if !(1..=1024).contains(&a.max_clients_per_uid) {
            c.fail(
                "api.max_clients_per_uid",
                a.max_clients_per_uid,
                "1 to 1024",
            );
        }
        if !(10..=60_000).contains(&a.request_timeout_ms) {
            c.fail(
                "api.request_timeout_ms",
                a.request_timeout_ms,
                "10 to 60000 ms",
            );
        }
        if !(100..=86_400_000).contains(&a.idle_timeout_ms)
            || a.idle_timeout_ms < a.request_timeout_ms
        {
            c.fail(
                "api.idle_timeout_ms",
                a.idle_timeout_ms,
                "100 to 86400000 ms and at least api.request_timeout_ms",
            );
        }
        if let Some(e) = &a.estop_socket {
            if e.as_os_str().is_empty() || *e == a.socket {
                c.fail(
                    "api.estop_socket",
                    format!("{:?}", e.display().to_string()),
                    "a socket path other than api.socket",
                );
            }
        }
        if a.socket_group.as_deref() == Some("") {
            c.fail("api.socket_group", "\"\"", "a group name or numeric gid");
        }
        if a.allowed_users.iter().any(String::is_empty) {
            c.fail(
                "api.allowed_users",
                format!("{:?}", a.allowed_users),
                "user names or numeric uids (no empty names)",
            );
        }
        if let Some(g) = &a.allowed_groups {
            if g.iter().any(String::is_empty) {
                c.fail(
                    "api.allowed_groups",
                    format!("{g:?}"),
                    "group names or numeric gids (no empty names)",
                );
            }
        }
    }

    /// The `[telemetry]` keys.
    fn check_telemetry(&self, c: &mut Checker) {
        let mut c = c.scope("");
        if !(16..=1 << 22).contains(&self.telemetry.ring_capacity) {
            c.fail(
                "telemetry.ring_capacity",
                self.telemetry.ring_capacity,
                "16 to 4194304",
            );
        }
        let t = &self.telemetry;
        if !(64..=1 << 22).contains(&t.can_ring_capacity) {
            c.fail(
                "telemetry.can_ring_capacity",
                t.can_ring_capacity,
                "64 to 4194304",
            );
        }
        if t.mcap.as_ref().is_some_and(|p| p.as_os_str().is_empty()) {
            c.fail("telemetry.mcap", "\"\"", "a file path");
        }
        if t.mcap_rotate_mb > 1 << 20 {
            c.fail(
                "telemetry.mcap_rotate_mb",
                t.mcap_rotate_mb,
                "0 (never) to 1048576",
            );
        }
        if t.mcap_budget_mb == 0 || t.mcap_budget_mb < t.mcap_rotate_mb * 2 {
            c.fail(
                "telemetry.mcap_budget_mb",
                t.mcap_budget_mb,
                "at least 1 and at least twice mcap_rotate_mb",
            );
        }
        if !(t.scene_hz.is_finite() && t.scene_hz > 0.0 && t.scene_hz <= 1000.0) {
            c.fail("telemetry.scene_hz", t.scene_hz, "> 0 and <= 1000");
        }
        let l = &t.live;
        if l.listen.parse::<std::net::SocketAddr>().is_err() {
            c.fail(
                "telemetry.live.listen",
                format!("{:?}", l.listen),
                "IP:PORT, e.g. 127.0.0.1:8765",
            );
        }
        if !(l.rate_hz.is_finite() && l.rate_hz > 0.0 && l.rate_hz <= 1000.0) {
            c.fail("telemetry.live.rate_hz", l.rate_hz, "> 0 and <= 1000");
        }
        if !(1..=64).contains(&l.max_clients) {
            c.fail("telemetry.live.max_clients", l.max_clients, "1 to 64");
        }
        if !(128..=1 << 20).contains(&l.client_buffer_kb) {
            c.fail(
                "telemetry.live.client_buffer_kb",
                l.client_buffer_kb,
                "128 to 1048576",
            );
        }
    }
}
