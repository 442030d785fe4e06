/* A stand-in libHD for the tests: exports the HD API functions teletune's binding calls and
 * simulates a 3-joint device (joint inertia 1e-3 kg m^2, damping 0.01 N m s/rad), with a
 * scheduler thread calling the registered callbacks every millisecond. Test hooks (fake_*)
 * inject errors and read what the binding did. Built by tests/test_hd.py with gcc. */
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

typedef unsigned int HHD;
typedef unsigned int HDCallbackCode;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);
typedef struct { unsigned int errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define MAXCB 8
static HDSchedulerCallback cbs[MAXCB];
static void *cbdata[MAXCB];
static int ncb_active = 0;
static pthread_t thr;
static volatile int running = 0;
static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static unsigned int errs[64];
static int nerr = 0;
static double q[3] = {0.1, 0.2, 0.3}, qd[3] = {0, 0, 0}, torque_mNm[3] = {0, 0, 0};
static int in_frame = 0, frames = 0, enabled_caps[8], ncaps = 0;

static void push(unsigned int code) { if (nerr < 64) errs[nerr++] = code; }
void fake_push_error(unsigned int code) { pthread_mutex_lock(&mu); push(code); pthread_mutex_unlock(&mu); }
int fake_active_callbacks(void) { return ncb_active; }
int fake_frames(void) { return frames; }
int fake_scheduler_running(void) { return running; }
void fake_last_torque(double *out) { pthread_mutex_lock(&mu); memcpy(out, torque_mNm, sizeof torque_mNm); pthread_mutex_unlock(&mu); }
void fake_set_angles(const double *in) { pthread_mutex_lock(&mu); memcpy(q, in, sizeof q); memset(qd, 0, sizeof qd); pthread_mutex_unlock(&mu); }
int fake_enabled(unsigned int cap) { for (int i = 0; i < ncaps; i++) if (enabled_caps[i] == (int)cap) return 1; return 0; }

HHD hdInitDevice(const char *name) {
    if (name && strcmp(name, "missing") == 0) { fake_push_error(0x0300); return 0xFFFFFFFFu; } /* HD_DEVICE_FAULT */
    return 1;
}
void hdDisableDevice(HHD h) { (void)h; }
void hdMakeCurrentDevice(HHD h) { (void)h; }
HDErrorInfo hdGetError(void) {
    HDErrorInfo e = {0, 0, 1};
    pthread_mutex_lock(&mu);
    if (nerr > 0) { e.errorCode = errs[0]; memmove(errs, errs + 1, (size_t)(--nerr) * sizeof errs[0]); e.internalErrorCode = 7; }
    pthread_mutex_unlock(&mu);
    return e;
}
const char *hdGetErrorString(unsigned int code) { (void)code; return "fake error"; }
void hdEnable(unsigned int cap) { if (ncaps < 8) enabled_caps[ncaps++] = (int)cap; }
void hdDisable(unsigned int cap) { (void)cap; }

static void *loop(void *arg) {
    (void)arg;
    while (running) {
        for (int i = 0; i < MAXCB; i++) {
            HDSchedulerCallback cb = cbs[i];
            if (cb && cb(cbdata[i]) == 0) { cbs[i] = 0; ncb_active--; }
        }
        usleep(1000);
    }
    return 0;
}
void hdStartScheduler(void) { if (!running) { running = 1; pthread_create(&thr, 0, loop, 0); } }
static double committed_mNm[3] = {0, 0, 0}, max_abs_mNm = 0;
void hdStopScheduler(void) {
    if (running) { running = 0; pthread_join(thr, 0); }
    /* FAKE_HD_LOG=PATH: what the device was last sent by a frame, the largest torque it was
       ever sent, and the frame count, written when the scheduler stops */
    const char *log = getenv("FAKE_HD_LOG");
    if (log) {
        FILE *fh = fopen(log, "w");
        if (fh) {
            fprintf(fh, "%.17g %.17g %.17g %.17g %d\n", committed_mNm[0], committed_mNm[1], committed_mNm[2], max_abs_mNm, frames);
            fclose(fh);
        }
    }
}
unsigned long hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, unsigned short prio) {
    (void)prio;
    for (int i = 0; i < MAXCB; i++) if (!cbs[i]) { cbs[i] = cb; cbdata[i] = data; ncb_active++; return (unsigned long)(i + 1); }
    fake_push_error(0x0501); /* HD_SCHEDULER_FULL */
    return 0;
}
void hdUnschedule(unsigned long h) { if (h >= 1 && h <= MAXCB && cbs[h - 1]) { cbs[h - 1] = 0; ncb_active--; } }
void hdBeginFrame(HHD h) { (void)h; if (in_frame) fake_push_error(0x0400); in_frame = 1; }
void hdEndFrame(HHD h) {
    (void)h;
    if (!in_frame) fake_push_error(0x0401);
    in_frame = 0;
    pthread_mutex_lock(&mu);
    for (int i = 0; i < 3; i++) { /* the frame commits the torque */
        committed_mNm[i] = torque_mNm[i];
        if (torque_mNm[i] > max_abs_mNm) max_abs_mNm = torque_mNm[i];
        if (-torque_mNm[i] > max_abs_mNm) max_abs_mNm = -torque_mNm[i];
    }
    /* FAKE_HD_HAND=K [N m/rad]: a hand holding the stylus where it was at the first frame,
       a spring K with critical damping on each joint (what a user's grip does) */
    static double grip[3];
    static int gripped = 0;
    const char *hand = getenv("FAKE_HD_HAND");
    double k_hand = hand ? atof(hand) : 0.0;
    if (k_hand > 0 && !gripped) { memcpy(grip, q, sizeof q); gripped = 1; }
    for (int i = 0; i < 3; i++) { /* 1 ms of the simulated joints */
        double t_hand = k_hand > 0 ? -k_hand * (q[i] - grip[i]) - 2.0 * sqrt(k_hand * 1e-3) * qd[i] : 0.0;
        double acc = (torque_mNm[i] * 1e-3 + t_hand - 0.01 * qd[i]) / 1e-3;
        qd[i] += 1e-3 * acc;
        q[i] += 1e-3 * qd[i];
    }
    frames++;
    { /* FAKE_HD_ERROR_AFTER=N [FAKE_HD_ERROR_CODE=0x0302]: one device error after N frames */
        static int fired = 0;
        const char *after = getenv("FAKE_HD_ERROR_AFTER");
        if (after && !fired && frames >= atoi(after)) {
            const char *code = getenv("FAKE_HD_ERROR_CODE");
            push(code ? (unsigned int)strtoul(code, 0, 0) : 0x0302u);
            fired = 1;
        }
    }
    pthread_mutex_unlock(&mu);
}
void hdGetDoublev(unsigned int pname, double *out) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2100) memcpy(out, q, sizeof q); else push(0x0100); /* HD_INVALID_ENUM */
    pthread_mutex_unlock(&mu);
}
void hdSetDoublev(unsigned int pname, const double *in) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2703) memcpy(torque_mNm, in, sizeof torque_mNm); else push(0x0100);
    pthread_mutex_unlock(&mu);
}
