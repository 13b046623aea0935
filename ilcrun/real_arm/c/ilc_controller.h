/* ilc_controller.h: the feedback term of law (4) as C, for a real-time loop (written by `ilcrun codegen`).
 *
 * What it computes. At sample k of the trial (t_k = k ILC_DT, k = 0 .. ILC_N - 1) and the measured state
 * (q, q') of every joint, the input u_k of the real-arm controller of ilcrun (Python:
 * ilcrun.real_arm.FeedbackController.compute_input), generated from the CasADi expressions of ilcrun's compiled
 * step (ilcrun.loop.casadi_step; the arm's dynamics transcribed from its Pinocchio model, ilcrun.model.symbolic):
 *
 *   paper kind:  e_fb = c_k - U0 h(q) - U1 J(q) q' - U2 L2,  c_k = sum_i Ups^fb_i y_d^(i)(t_k)
 *                u    = P (w_k + Gamma Ups_r D(x)^-1 Ups_r^-1 e_fb),   D(x) = J M(q)^-1 S       (paper eqs. (4)-(6))
 *                loop model:          L2 = J a0(x) + J' q' (the model's y'' without input), P = (I + Gamma Ups_r)^-1
 *                loop previous_step:  L2 = y''_{k-1}, the output's measured 2nd derivative one sample earlier, P = I
 *   pd, state:   u = w_k + c_k - Gamma K_s x,  x = [q; q'],  c_k = Gamma K_s x*(t_k) (x* the quasi-static path)
 *   then, with input limits (robot.effort_limits): u = min(max(u, -limit), limit).
 *
 * w_k is the feedforward of the trial (a table of ILC_N x ILC_M numbers, row k = sample k), c_k the reference
 * term (a table built in). Which kind, loop, gains, limits, arm and trial this copy was generated for:
 * ilc_config.h.
 *
 * Units: q in rad (m for a prismatic joint), q' in rad/s (m/s), y'' in the output's unit per s^2 (rad/s^2 for an
 * angle), q'' in rad/s^2 (m/s^2), u in N m (N). Arrays are double, joints in the URDF order of
 * ilc_joint_names[] (ILC_NQ, passive joints included), inputs in the order of ilc_actuated_names[] (ILC_M),
 * outputs 0 .. ILC_P - 1.
 *
 * The state it keeps (ilc_controller_state, one per controller, no allocation, no global mutable state):
 *   the feedforward table in use, the number of calls since the last reset, y''_{k-1} (ddy_prev) and the previous
 *   call's q, q' (for ilc_controller_step_ddq), and the CasADi work arrays.
 *
 * Calling it from a 1-4 kHz loop (the loop's period must be ILC_DT: w_k and c_k are held over one sample):
 *
 *   ilc_controller_state s;
 *   ilc_controller_init(&s, NULL);          // NULL: the built-in feedforward of the trial; or a table w[ILC_N*ILC_M]
 *   for (k = 0; k < ILC_N; ++k) {           // every ILC_DT, from the config's q0 at rest
 *       read_encoders(q, dq);                                  // all ILC_NQ joints
 *       rc = ilc_controller_step(&s, k, q, dq, k ? ddy : NULL, u);   // ddy: y''_{k-1} (read by previous_step only)
 *       if (rc != ILC_OK) { safe_stop(ilc_error_message(rc)); break; }
 *       send_to_motors(u);                                     // ILC_M inputs
 *       measure_output_acceleration(ddy);                      // y''_k for the next call (previous_step)
 *   }
 *   ilc_controller_reset(&s);               // before the next trial (same table), or ilc_controller_init(&s, w_next)
 *
 * A call does a fixed number of floating-point operations (no loop over the trial, no allocation, no system
 * call), so its time does not depend on k; `replay` measures it.
 *
 * Linking: `make` builds libilc_controller.a (and libilc_controller.so); compile your loop with
 * `cc -O2 -I DIR -c loop.c` and link `cc loop.o DIR/libilc_controller.a -lm -o loop`.
 */
#ifndef ILC_CONTROLLER_H
#define ILC_CONTROLLER_H

#include "ilc_config.h"
#include "ilc_casadi.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Return codes of every function (ilc_error_message gives the text). On an error u_out is not written and the state
 * is unchanged. */
#define ILC_OK 0
#define ILC_E_ARGUMENT 1      /* a NULL state, q, dq or u_out */
#define ILC_E_SAMPLE 2        /* k outside 0 .. ILC_N - 1 */
#define ILC_E_NOT_FINITE 3    /* q, dq or a feedforward entry is NaN or infinite; ddy_prev or ddq_prev too where
                               * they are read (loop previous_step; loop model and the pd and state kinds ignore them) */
#define ILC_E_NEED_DDY 4      /* loop previous_step: y''_{k-1} (or q''_{k-1}) missing after the first call */
#define ILC_E_NO_PREVIOUS 5   /* loop previous_step: q''_{k-1} given at the first call after a reset (no previous
                               * sample); other laws ignore ddq_prev */
#define ILC_E_INPUT 6         /* the computed u is not finite (D(x) singular: the relative degree is lost) */
#define ILC_E_EVALUATION 7    /* the generated function failed */

typedef struct {
    const double *w;                       /* feedforward table in use, ILC_N x ILC_M, row-major */
    long calls;                            /* calls since the last reset */
    double ddy_prev[ILC_P];                /* y''_{k-1} (0 at the first call) */
    double q_prev[ILC_NQ], dq_prev[ILC_NQ]; /* the previous call's state (for q''_{k-1} -> y''_{k-1}) */
    casadi_int iw[ilc_input_SZ_IW + ilc_output_acc_SZ_IW + 1];
    casadi_real work[ilc_input_SZ_W + ilc_output_acc_SZ_W + 1];
} ilc_controller_state;

/* Start a controller: w = NULL uses the feedforward table built in (ilc_feedforward_table, the trial of
 * ilc_config.h); otherwise w points at ILC_N x ILC_M doubles (row k = w_k, e.g. the next trial's feedforward of
 * `ilcrun learn`), which must stay valid while the controller is used (not copied; checked to be finite). Calls
 * ilc_controller_reset. */
int ilc_controller_init(ilc_controller_state *s, const double *w);

/* Start a trial: no previous sample (y''_{-1} = 0, as in ilcrun's closed-loop core at k = 0). */
void ilc_controller_reset(ilc_controller_state *s);

/* u_out[ILC_M] at sample k for the measured q[ILC_NQ], dq[ILC_NQ]. ddy_prev[ILC_P] is the output's measured y''
 * of the previous sample: read by loop previous_step (NULL at the first call: 0 is used; NULL after it is
 * ILC_E_NEED_DDY), ignored otherwise (NULL allowed). */
int ilc_controller_step(ilc_controller_state *s, int k, const double *q, const double *dq, const double *ddy_prev,
                        double *u_out);

/* The same with the joints' measured accelerations of the previous sample, ddq_prev[ILC_NQ], instead of y'':
 * y''_{k-1} = J(q_{k-1}) q''_{k-1} + J'(q_{k-1}, q'_{k-1}) q'_{k-1}, with the state of the previous call. */
int ilc_controller_step_ddq(ilc_controller_state *s, int k, const double *q, const double *dq,
                            const double *ddq_prev, double *u_out);

/* The sample k of time t [s]: the nearest grid point, floor(t / ILC_DT + 1/2); -1 outside the trial. */
int ilc_sample_of_time(double t);

/* The text of a return code. */
const char *ilc_error_message(int code);

/* The tables and names built in (ilc_table.c). */
extern const double ilc_feedforward_table[ILC_N * ILC_M];  /* w_k of the trial of ilc_config.h */
extern const double ilc_reference_table[ILC_N * ILC_M];    /* c_k */
extern const double ilc_u_limit[ILC_M];                    /* |u_i| <= limit_i (ILC_HAS_U_LIMIT), else 0 */
extern const char *const ilc_joint_names[ILC_NQ];
extern const char *const ilc_actuated_names[ILC_M];

#ifdef __cplusplus
}
#endif
#endif
