//! Real-time scheduling and CPU affinity for the control loop's thread.

/// Real-time scheduling and CPU affinity for the calling thread (the control loop). Each
/// request that the OS refuses is reported and skipped: the loop still runs.
pub fn tune_loop_thread(rt_priority: Option<i32>, cpu: Option<usize>) -> Vec<String> {
    let mut notes = Vec::new();
    #[cfg(target_os = "linux")]
    {
        if let Some(cpu) = cpu {
            // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it (the
            // index is checked against its size), and sched_setaffinity only reads it.
            let ok = unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                if cpu < 8 * std::mem::size_of::<libc::cpu_set_t>() {
                    libc::CPU_SET(cpu, &mut set);
                    libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
                } else {
                    false
                }
            };
            notes.push(if ok {
                format!("control loop pinned to CPU {cpu}")
            } else {
                format!("could not pin the control loop to CPU {cpu}: {}", std::io::Error::last_os_error())
            });
        }
        if let Some(prio) = rt_priority {
            let param = libc::sched_param { sched_priority: prio };
            // SAFETY: pid 0 is the calling thread; `param` lives across the call.
            let ok = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 };
            notes.push(if ok {
                format!("control loop at real-time priority SCHED_FIFO {prio}")
            } else {
                format!(
                    "real-time priority refused ({}): the loop runs with normal scheduling (run as root or grant CAP_SYS_NICE)",
                    std::io::Error::last_os_error()
                )
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    if rt_priority.is_some() || cpu.is_some() {
        notes.push("--rt-priority / --loop-cpu are Linux only: ignored".into());
    }
    notes
}

