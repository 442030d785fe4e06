/* teletune's servo callback for libHD, in C so that it never waits for Python (issue 16).
 *
 * libHD's servo thread calls teletune_servo() at 1 kHz for each scheduled device. A callback
 * written in Python must take the interpreter's lock (the GIL) on every call, so it waits
 * whenever the worker's Python code holds it, and a stalled servo loop trips the device's
 * watchdog, which turns forces off. This one touches no Python object: it exchanges the joint
 * state and the torque command with the worker through the shared teletune_servo_t below
 * (server/realtime/hd.py declares the same layout with ctypes), each direction a seqlock.
 *
 * Per call, for its device: hdMakeCurrentDevice (several devices), hdBeginFrame, the joint
 * angles and the Cartesian position (for `teletune omni check`), the calibration check until HD_CALIBRATION_OK (an update where libHD asks for one),
 * the torque command clamped per joint (zero until calibrated and while a fault is latched),
 * hdEndFrame (every path ends the frame it began), the joint rates (first-order filtered
 * difference), the motor temperatures every 100 calls where the device reports them, and the
 * error stack drained: every code is latched; HD_WARM_MOTORS turns force output off (the
 * vendor's ErrorHandling sample); a scheduler error (hduIsSchedulerError: HD_COMM_ERROR,
 * HD_COMM_CONFIG_ERROR, HD_TIMER_ERROR, HD_INVALID_PRIORITY, HD_SCHEDULER_FULL) ends the
 * callback with HD_CALLBACK_DONE, as the vendor's samples and the drivers do.
 *
 * libHD's functions come as addresses from Python (the library may be any libHD.so, or the
 * tests' stand-in), so this file needs no OpenHaptics headers to build. Built by server/realtime/hd.py
 * with gcc on first use, into teletune's cache directory. Units: rad, rad/s, mN m, s. */
#include <math.h>
#include <stdint.h>
#include <time.h>

typedef unsigned int HHD;
typedef struct { unsigned int errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define HD_CALLBACK_DONE 0u
#define HD_CALLBACK_CONTINUE 1u
#define HD_CURRENT_JOINT_ANGLES 0x2100u
#define HD_CURRENT_POSITION 0x2050u
#define HD_CURRENT_JOINT_TORQUE 0x2703u
#define HD_MOTOR_TEMPERATURE 0x2605u
#define HD_FORCE_OUTPUT 0x4000u
#define HD_CALIBRATION_OK 0x5000u
#define HD_CALIBRATION_NEEDS_UPDATE 0x5001u
#define HD_INVALID_ENUM 0x0100u
#define HD_WARM_MOTORS 0x0200u

#define NFAULT 16
#define NPERIOD 4096
#define TEMPERATURE_EVERY 100

typedef struct {
    /* libHD's functions (addresses handed over by server/realtime/hd.py) */
    void (*begin_frame)(HHD);
    void (*end_frame)(HHD);
    void (*make_current)(HHD);
    void (*get_doublev)(unsigned int, double *);
    void (*set_doublev)(unsigned int, const double *);
    HDErrorInfo (*get_error)(void);
    unsigned int (*check_calibration)(void);
    void (*update_calibration)(unsigned int);
    void (*disable)(unsigned int);
    /* configuration, written before the callback is scheduled */
    uint32_t handle;
    uint32_t calibration_style;
    int32_t make_current_each;  /* hdMakeCurrentDevice(handle) before the frame: several devices */
    int32_t read_temperature;   /* try HD_MOTOR_TEMPERATURE; cleared when the device has none */
    double limits_mNm[3];       /* per-joint clamp [mN m] */
    double vel_wc;              /* the rate filter's cut-off [rad/s] */
    /* the torque command, written by the worker: seqlock (odd while being written) */
    volatile uint32_t cmd_seq;
    uint32_t pad0;
    double tau_mNm[3];
    /* the state, written here: seqlock */
    volatile uint32_t state_seq;
    uint32_t pad1;
    double q[3], qd[3];         /* [rad], [rad/s] */
    double t;                   /* [s] CLOCK_MONOTONIC of the read */
    double sent_mNm[3];         /* what the frame committed */
    double position_mm[3];      /* HD_CURRENT_POSITION [mm], the device's frame */
    double temperature[3];      /* HD_MOTOR_TEMPERATURE as reported (NaN: none read) */
    /* status */
    volatile int64_t callbacks;
    volatile int32_t calibrated;
    volatile uint32_t calibration;  /* the last hdCheckCalibration() */
    volatile int32_t updates;       /* hdUpdateCalibration calls */
    volatile int32_t faulted;       /* latched: zero torque until the worker clears it */
    volatile int32_t stop;          /* set on close: the next call returns HD_CALLBACK_DONE */
    volatile int32_t done;          /* 1: ended by a stop, 2: ended by a scheduler error */
    volatile uint32_t nfaults;      /* codes appended so far; faults[i % NFAULT] */
    uint32_t faults[NFAULT];
    volatile uint32_t nperiods;     /* the call-to-call periods [us], a ring */
    float periods_us[NPERIOD];
    double t_prev;
    double last_mNm[3];             /* the last whole command read */
} teletune_servo_t;

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int scheduler_error(unsigned int code) {
    return code == 0x0302u || code == 0x0303u || code == 0x0304u || code == 0x0500u || code == 0x0501u;
}

static void latch(teletune_servo_t *s, unsigned int code) {
    uint32_t i = s->nfaults;
    s->faults[i % NFAULT] = code;
    __atomic_store_n(&s->nfaults, i + 1, __ATOMIC_RELEASE);
    s->faulted = 1;
}

/* the newest whole torque command; the previous one if the worker is in the middle of writing
   (this thread never waits for it) */
static void command(teletune_servo_t *s, double *out) {
    uint32_t a = __atomic_load_n(&s->cmd_seq, __ATOMIC_ACQUIRE);
    if (!(a & 1u)) {
        double c[3] = {s->tau_mNm[0], s->tau_mNm[1], s->tau_mNm[2]};
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        if (__atomic_load_n(&s->cmd_seq, __ATOMIC_RELAXED) == a)
            for (int i = 0; i < 3; i++) s->last_mNm[i] = c[i];
    }
    for (int i = 0; i < 3; i++) out[i] = s->last_mNm[i];
}

unsigned int teletune_servo(void *data) {
    teletune_servo_t *s = (teletune_servo_t *)data;
    if (s->stop) {
        s->done = 1;
        return HD_CALLBACK_DONE;
    }
    double t = now_s();
    if (s->t_prev > 0.0) {
        uint32_t k = s->nperiods;
        s->periods_us[k % NPERIOD] = (float)((t - s->t_prev) * 1e6);
        __atomic_store_n(&s->nperiods, k + 1, __ATOMIC_RELEASE);
    }
    double dt = s->t_prev > 0.0 ? t - s->t_prev : 0.0;
    s->t_prev = t;
    if (s->make_current_each) s->make_current(s->handle);

    double q[3] = {0.0, 0.0, 0.0}, pos[3] = {0.0, 0.0, 0.0}, tau[3] = {0.0, 0.0, 0.0}, temp[3] = {NAN, NAN, NAN};
    int read_temp = s->read_temperature && (s->callbacks % TEMPERATURE_EVERY) == 0;
    unsigned int temp_error = 0;
    s->begin_frame(s->handle);
    s->get_doublev(HD_CURRENT_JOINT_ANGLES, q);
    s->get_doublev(HD_CURRENT_POSITION, pos);
    if (!s->calibrated) {  /* the drivers' rule: no torque before HD_CALIBRATION_OK */
        unsigned int st = s->check_calibration();
        s->calibration = st;
        if (st == HD_CALIBRATION_NEEDS_UPDATE) {
            s->update_calibration(s->calibration_style);
            s->updates++;
        } else if (st == HD_CALIBRATION_OK) {
            s->calibrated = 1;
        }
    }
    if (s->calibrated && !s->faulted) {
        command(s, tau);
        for (int i = 0; i < 3; i++) {  /* per joint, in the binding (vendor sample's limits) */
            double lim = s->limits_mNm[i];
            tau[i] = tau[i] > lim ? lim : (tau[i] < -lim ? -lim : tau[i]);
            if (!isfinite(tau[i])) tau[i] = 0.0;
        }
    }
    s->set_doublev(HD_CURRENT_JOINT_TORQUE, tau);
    if (read_temp) {
        s->get_doublev(HD_MOTOR_TEMPERATURE, temp);
        HDErrorInfo e = s->get_error();
        temp_error = e.errorCode;
    }
    s->end_frame(s->handle);

    /* the state: angles, filtered rates, what was sent */
    __atomic_store_n(&s->state_seq, s->state_seq + 1u, __ATOMIC_RELAXED);  /* odd: being written */
    __atomic_thread_fence(__ATOMIC_RELEASE);
    double a = dt > 0.0 ? 1.0 - exp(-s->vel_wc * dt) : 0.0;
    for (int i = 0; i < 3; i++) {
        if (dt > 0.0) s->qd[i] += a * ((q[i] - s->q[i]) / dt - s->qd[i]);
        s->q[i] = q[i];
        s->sent_mNm[i] = tau[i];
        s->position_mm[i] = pos[i];
        if (read_temp && temp_error == 0) s->temperature[i] = temp[i];
    }
    s->t = t;
    __atomic_store_n(&s->state_seq, s->state_seq + 1u, __ATOMIC_RELEASE);  /* even: whole */
    s->callbacks++;

    unsigned int ret = HD_CALLBACK_CONTINUE;
    if (temp_error == HD_INVALID_ENUM) {
        s->read_temperature = 0;  /* this device has no temperature query: not a fault */
    } else if (temp_error != 0) {
        latch(s, temp_error);
        if (scheduler_error(temp_error)) ret = HD_CALLBACK_DONE;
    }
    for (HDErrorInfo e = s->get_error(); e.errorCode != 0; e = s->get_error()) {
        latch(s, e.errorCode);
        if (e.errorCode == HD_WARM_MOTORS) s->disable(HD_FORCE_OUTPUT);
        if (scheduler_error(e.errorCode)) ret = HD_CALLBACK_DONE;
    }
    if (ret == HD_CALLBACK_DONE) s->done = 2;
    return ret;
}

/* the struct's size, for server/realtime/hd.py to check its ctypes layout against */
unsigned long teletune_servo_size(void) { return (unsigned long)sizeof(teletune_servo_t); }
